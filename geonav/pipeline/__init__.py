"""One function per user task, chaining io, ml and core."""
