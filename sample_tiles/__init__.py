"""Sample tiles shipped with lrnav-geo as package data (``geonav.sample_tiles``); see README.md here."""
