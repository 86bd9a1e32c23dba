"""A software prefetch for numba kernels (``llvm.prefetch``): the search is bound by memory latency.

``prefetch(a, i)`` asks the CPU to bring ``a[i]``'s cache line in (read, high locality) and returns at
once; it never faults, whatever the address, and changes no value (a hint only). (numba's on-disk cache
keys a kernel on its own source file: after editing this module, touch the files of the kernels that
use it — ``core/astar.py``, ``core/bound.py`` — so that they are compiled again.)
"""
from __future__ import annotations

from llvmlite import binding as _llvm
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic

__all__ = ["prefetch", "prefetch_write"]

#: the intrinsic's name as this LLVM mangles it: opaque pointers (LLVM >= 17 only has them) or ``i8*``
#: (LLVM's IR reader remangles the other spelling anyway)
_NAME = "llvm.prefetch.p0" if _llvm.llvm_version_info[0] >= 17 else "llvm.prefetch.p0i8"


def _make(rw: int, doc: str):
    @intrinsic
    def _prefetch(typingctx, arr, idx):
        if not (isinstance(arr, types.Array) and arr.ndim == 1 and isinstance(idx, types.Integer)):
            return None
        sig = types.void(arr, idx)

        def codegen(context, builder, signature, args):
            aty = signature.args[0]
            ary = context.make_array(aty)(context, builder, args[0])
            ptr = cgutils.get_item_pointer(context, builder, aty, ary, [args[1]], wraparound=False)
            i32, i8p = ir.IntType(32), ir.IntType(8).as_pointer()
            fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                                _NAME)
            # (address, rw: 0 read / 1 write, locality = 3: keep in all cache levels, cache type = 1: data)
            builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, rw), ir.Constant(i32, 3), ir.Constant(i32, 1)])
            return context.get_dummy_value()

        return sig, codegen

    _prefetch.__doc__ = doc
    return _prefetch


prefetch = _make(0, "``prefetch(a, i)`` inside a numba function: a hint that ``a[i]`` (1-D) is read soon.")
prefetch_write = _make(1, "``prefetch_write(a, i)``: a hint that ``a[i]`` (1-D) is written soon.")
