"""The numeric routines the Python path runs, bound for compiled code: numpy's own BLAS
(`cblas_dgemv`, `cblas_dgemm`, `cblas_dsyrk`) and LAPACK (`dsyevd`, behind `np.linalg.eigh`),
scipy's LAPACK `dsyev` (behind `scipy.linalg.lapack.dsyev`) and numpy's float64 `exp` loop.

Why not plain loops: a sum of products depends on its order and on fused multiply-adds, and the
BLAS kernels choose both per CPU (here OpenBLAS's SkylakeX kernels); numpy's float64 `exp` is its
own AVX-512 code, which differs from the C library's `exp` in the last bit for about 5 % of
arguments. So the compiled path calls the very functions numpy and scipy call, with the arguments
they pass (numpy's `matmul` loop: `phi @ T` is a row-major transposed gemv, `A @ B` a row-major
gemm, `T.T @ T` a syrk whose upper triangle is mirrored), and gets the same bits.

The functions are found through the loaded extension modules (no paths), registered with LLVM
under fixed names and declared as external functions, so cached compiled code links against them
in every process. `check()` compares each binding with numpy and scipy on random data; the fast
path is only used when it passes.
"""

from __future__ import annotations

import ctypes
import functools
from typing import Any

import llvmlite.binding as llvm
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import get_cython_function_address, intrinsic

from marl_ros.core.fast import cache  # noqa: F401  (before the first cached function)

ROW_MAJOR, NO_TRANS, TRANS, UPPER = 101, 111, 112, 121
_DOUBLE = 12  # numpy's type number of float64

_i32, _i64, _f64, _ptr = types.int32, types.int64, types.float64, types.uintp


class NativeUnavailable(RuntimeError):
    """The routines numpy and scipy use could not be bound (another BLAS build)."""


def _symbol(lib: ctypes.CDLL, names: tuple[str, ...]) -> int:
    for name in names:
        try:
            return ctypes.cast(getattr(lib, name), ctypes.c_void_p).value
        except AttributeError:
            continue
    raise NativeUnavailable(f"numpy's BLAS has none of {', '.join(names)} (an ILP64 "
                            "scipy-openblas build is expected, as in numpy's wheels)")


class _UFunc(ctypes.Structure):
    """The head of numpy's PyUFuncObject (stable C API layout)."""

    _fields_ = [("ob_refcnt", ctypes.c_ssize_t), ("ob_type", ctypes.c_void_p),
                ("nin", ctypes.c_int), ("nout", ctypes.c_int), ("nargs", ctypes.c_int),
                ("identity", ctypes.c_int), ("functions", ctypes.POINTER(ctypes.c_void_p)),
                ("data", ctypes.POINTER(ctypes.c_void_p)), ("ntypes", ctypes.c_int),
                ("reserved1", ctypes.c_int), ("name", ctypes.c_char_p),
                ("types", ctypes.POINTER(ctypes.c_char))]


def _exp_loop() -> int:
    """numpy's inner loop for float64 exp: the first (d->d) loop, the one np.exp selects."""
    head = _UFunc.from_address(id(np.exp))
    for k in range(head.ntypes):
        if ord(head.types[2 * k]) == _DOUBLE and ord(head.types[2 * k + 1]) == _DOUBLE:
            if head.data[k]:
                raise NativeUnavailable("numpy's float64 exp loop needs loop data")
            return int(head.functions[k])
    raise NativeUnavailable("numpy's exp has no float64 loop")


def _register() -> None:
    multiarray = ctypes.CDLL(np._core._multiarray_umath.__file__)
    linalg = ctypes.CDLL(np.linalg._umath_linalg.__file__)
    symbols = {
        "marl_ros_fast_dgemv": _symbol(multiarray, ("scipy_cblas_dgemv64_", "cblas_dgemv64_")),
        "marl_ros_fast_dgemm": _symbol(multiarray, ("scipy_cblas_dgemm64_", "cblas_dgemm64_")),
        "marl_ros_fast_dsyrk": _symbol(multiarray, ("scipy_cblas_dsyrk64_", "cblas_dsyrk64_")),
        "marl_ros_fast_dsyevd": _symbol(linalg, ("scipy_dsyevd_64_", "dsyevd_64_")),
        "marl_ros_fast_dsyev": get_cython_function_address("scipy.linalg.cython_lapack", "dsyev"),
        "marl_ros_fast_exp": _exp_loop(),
    }
    for name, address in symbols.items():
        llvm.add_symbol(name, address)


_register()

_dgemv = types.ExternalFunction("marl_ros_fast_dgemv", types.void(
    _i32, _i32, _i64, _i64, _f64, _ptr, _i64, _ptr, _i64, _f64, _ptr, _i64))
_dgemm = types.ExternalFunction("marl_ros_fast_dgemm", types.void(
    _i32, _i32, _i32, _i64, _i64, _i64, _f64, _ptr, _i64, _ptr, _i64, _f64, _ptr, _i64))
_dsyrk = types.ExternalFunction("marl_ros_fast_dsyrk", types.void(
    _i32, _i32, _i32, _i64, _i64, _f64, _ptr, _i64, _f64, _ptr, _i64))
# Fortran LAPACK: every argument by reference (scipy's: 32-bit ints; numpy's: 64-bit ints)
_dsyev = types.ExternalFunction("marl_ros_fast_dsyev", types.void(*([_ptr] * 9)))
_dsyevd = types.ExternalFunction("marl_ros_fast_dsyevd", types.void(*([_ptr] * 11)))
# numpy ufunc loop: (char **args, npy_intp *dimensions, npy_intp *steps, void *data)
_exp = types.ExternalFunction("marl_ros_fast_exp", types.void(_ptr, _ptr, _ptr, _ptr))


@njit(cache=True)
def vec_mat(x, m, out):
    """out = x @ m for x (F,) and a C-contiguous m (F, K), as numpy computes it."""
    f, k = m.shape
    _dgemv(ROW_MAJOR, TRANS, f, k, 1.0, m.ctypes.data, k, x.ctypes.data, 1, 0.0,
           out.ctypes.data, 1)


@njit(cache=True)
def mat_mat(a, a_trans, b, b_trans, out, m, n, p):
    """out (m, p) = A @ B as numpy's matmul does for C-contiguous operands (`*_trans` False) or
    Fortran-ordered ones (True: the buffer holds the transpose row by row); buffers of any
    shape with the right number of entries."""
    lda = m if a_trans else n
    ldb = n if b_trans else p
    _dgemm(ROW_MAJOR, TRANS if a_trans else NO_TRANS, TRANS if b_trans else NO_TRANS, m, p, n,
           1.0, a.ctypes.data, lda, b.ctypes.data, ldb, 0.0, out.ctypes.data, p)


@njit(cache=True)
def gram(theta, out):
    """out (N, N) = theta.T @ theta for a C-contiguous theta (d, N), as numpy computes it."""
    d, n = theta.shape
    _dsyrk(ROW_MAJOR, UPPER, TRANS, n, d, 1.0, theta.ctypes.data, n, 0.0, out.ctypes.data, n)
    for i in range(n):
        for j in range(i + 1, n):
            out[j, i] = out[i, j]


@njit(cache=True)
def syev(matrix, values, vectors, work, ints, chars):
    """`scipy.linalg.lapack.dsyev(matrix)`: eigenvalues ascending into `values`, eigenvectors
    into `vectors` (N * N, column-major as scipy returns them); returns LAPACK's info. Work
    arrays: `work` (3N - 1 doubles, scipy's default lwork), `ints` (3 int32), `chars` b"VU"."""
    n = matrix.shape[0]
    for i in range(n):
        for j in range(n):
            vectors[j * n + i] = matrix[i, j]
    ints[0] = n
    ints[1] = work.shape[0]
    base = ints.ctypes.data
    _dsyev(chars.ctypes.data, chars.ctypes.data + 1, base, vectors.ctypes.data, base,
           values.ctypes.data, work.ctypes.data, base + 4, base + 8)
    return ints[2]


@njit(cache=True)
def syevd(matrix, values, vectors):
    """`np.linalg.eigh(matrix)` (LAPACK dsyevd, lower triangle, workspace query first):
    eigenvalues into `values`, eigenvectors into `vectors` (N * N, row-major as numpy returns
    them); returns LAPACK's info (numpy raises LinAlgError when it is not 0)."""
    n = matrix.shape[0]
    a = np.empty(n * n)
    for i in range(n):
        for j in range(n):
            a[j * n + i] = matrix[i, j]
    ints = np.array([n, -1, -1, 0, 0])  # n, lwork, liwork, info, query's iwork size
    chars = np.array([ord("V"), ord("L")], dtype=np.uint8)
    query = np.zeros(1)
    base = ints.ctypes.data
    _dsyevd(chars.ctypes.data, chars.ctypes.data + 1, base, a.ctypes.data, base,
            values.ctypes.data, query.ctypes.data, base + 8, base + 32, base + 16, base + 24)
    work = np.empty(max(1, int(query[0])))
    iwork = np.empty(max(1, ints[4]), dtype=np.int64)
    ints[1] = work.shape[0]
    ints[2] = iwork.shape[0]
    _dsyevd(chars.ctypes.data, chars.ctypes.data + 1, base, a.ctypes.data, base,
            values.ctypes.data, work.ctypes.data, base + 8, iwork.ctypes.data, base + 16,
            base + 24)
    for i in range(n):
        for j in range(n):
            vectors[i * n + j] = a[j * n + i]
    return ints[3]


@njit(cache=True)
def exp_into(x, out, call):
    """out[:] = np.exp(x) with numpy's loop, for contiguous float64 x and out of equal length;
    `call` is an int64 work array of 5 entries."""
    call[0] = x.ctypes.data
    call[1] = out.ctypes.data
    call[2] = x.shape[0]
    call[3] = 8
    call[4] = 8
    base = call.ctypes.data
    _exp(base, base + 16, base + 24, 0)


@njit(cache=True)
def _pairwise_block(x, start, n):
    """numpy's pairwise_sum of x[start:start + n] for n <= 128: a plain loop below 8 entries,
    else eight accumulators."""
    if n < 8:
        total = 0.0
        for i in range(start, start + n):
            total += x[i]
        return total
    r0, r1, r2, r3 = x[start], x[start + 1], x[start + 2], x[start + 3]
    r4, r5, r6, r7 = x[start + 4], x[start + 5], x[start + 6], x[start + 7]
    i = start + 8
    while i < start + n - n % 8:
        r0 += x[i]
        r1 += x[i + 1]
        r2 += x[i + 2]
        r3 += x[i + 3]
        r4 += x[i + 4]
        r5 += x[i + 5]
        r6 += x[i + 6]
        r7 += x[i + 7]
        i += 8
    total = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < start + n:
        total += x[i]
        i += 1
    return total


@njit(cache=True)
def _pairwise_tree(x):
    """numpy's pairwise_sum of x beyond 128 entries: the sums of the halves (the first a
    multiple of 8) added, recursively; here with an explicit stack (numba's cache does not
    keep recursive functions)."""
    starts, sizes = np.empty(130, np.int64), np.empty(130, np.int64)
    stages, values = np.empty(130, np.int64), np.empty(130)
    starts[0], sizes[0], stages[0] = 0, x.shape[0], 0
    top, count = 1, 0
    while top:
        start, n, stage = starts[top - 1], sizes[top - 1], stages[top - 1]
        half = n // 2 - n // 2 % 8
        if n <= 128:
            values[count] = _pairwise_block(x, start, n)
            count += 1
            top -= 1
        elif stage < 2:  # the left half, then the right half
            stages[top - 1] = stage + 1
            starts[top] = start if stage == 0 else start + half
            sizes[top] = half if stage == 0 else n - half
            stages[top] = 0
            top += 1
        else:
            values[count - 2] = values[count - 2] + values[count - 1]
            count -= 1
            top -= 1
    return values[0]


@njit(cache=True)
def numpy_sum(x):
    """`x.sum()` (`np.add.reduce`) for a contiguous 1-D float64 array, in numpy's order."""
    n = x.shape[0]
    return 0.0 + (_pairwise_block(x, 0, n) if n <= 128 else _pairwise_tree(x))


@intrinsic
def fma(typingctx, x, y, z):
    """x * y + z rounded once (LLVM's fma: the FMA instruction of the CPU)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)

    return sig, codegen


# ----- borrowed arrays -------------------------------------------------------------------------


def c_arrays(tup: Any) -> Any:
    """The named tuple `tup` with each array a writable C-contiguous copy: numba types an
    array by its layout and read-only flag too, and a kernel compiles once more for each
    (about a minute with the whole-run kernels inlined)."""
    return type(tup)(*(np.array(v, order="C") if isinstance(v, np.ndarray) else v
                       for v in tup))


@intrinsic
def borrowed(typingctx, tup):
    """The tuple `tup` with every array in it as a borrowed view: the same data, shape and
    strides, no reference count (a null meminfo). Numba takes and drops a reference to every
    array of a tuple each time the tuple is bound to a new name, which inlining does for each
    argument of each inlined call: about 250 atomic increments and decrements per PST step (a
    third of it). On a null meminfo they do nothing. Only for tuples whose arrays the caller
    keeps alive for the whole call and that nothing stores beyond it (the kernels' parameter,
    state and work tuples)."""
    if not isinstance(tup, types.BaseTuple):
        return None

    def borrow(context, builder, typ, value):
        # into the tuples inside too (`sims.AnySim`): the result counts as a new reference, so
        # an array left with its meminfo would be released once more than it was taken
        for k, member in enumerate(typ.types):
            if isinstance(member, types.Array):
                view = context.make_array(member)(context, builder,
                                                  value=builder.extract_value(value, k))
                view.meminfo = context.get_constant_null(types.MemInfoPointer(member.dtype))
                view.parent = context.get_constant_null(types.pyobject)
                value = builder.insert_value(value, view._getvalue(), k)
            elif isinstance(member, types.BaseTuple):
                inner = borrow(context, builder, member, builder.extract_value(value, k))
                value = builder.insert_value(value, inner, k)
        return value

    def codegen(context, builder, signature, args):
        return borrow(context, builder, tup, args[0])

    return tup(tup), codegen


# ----- the same products as loops ------------------------------------------------------------
# OpenBLAS's level-3 kernels pay a fixed cost per call (packing, blocking) that dominates at
# N = 3: the syrk of a 436 x 3 Theta takes 10 us, its loop 0.5 us. Their arithmetic is one
# fused multiply-add chain per entry over each K block, and the blocks are added to the result
# in order; the block size follows OpenBLAS's rule (`block_lengths`) with the kernel's GEMM_Q.
# `loop_plan` finds the Q for which the loops give numpy's bits for a shape, or says to call
# BLAS; the kernels use whichever it chose.


@njit(cache=True)
def _block_end(start, k, q):
    """End of the K block starting at `start`: OpenBLAS's syrk driver rule (GEMM_Q = q; a
    remainder between q and 2q is halved, rounded up: (rest + 1) / 2, so an odd d such as
    PST pairs' 1290 = 384 + 384 + 261 + 261 has odd blocks)."""
    rest = k - start
    if rest >= 2 * q:
        return start + q
    if rest > q:
        return start + (rest + 1) // 2
    return k


@njit(cache=True, inline="always")
def _gram3_row(x, k, a00, a01, a02, a11, a12, a22):
    """The six upper-triangle chains of a 3-column Theta (flat, row-major `x`) one row on."""
    x0, x1, x2 = x[3 * k], x[3 * k + 1], x[3 * k + 2]
    return (fma(x0, x0, a00), fma(x0, x1, a01), fma(x0, x2, a02), fma(x1, x1, a11),
            fma(x1, x2, a12), fma(x2, x2, a22))


@njit(cache=True, inline="always")
def _gram3_rows(x, start, end, a00, a01, a02, a11, a12, a22):
    """The six chains continued over rows start..end-1."""
    for k in range(start, end):
        a00, a01, a02, a11, a12, a22 = _gram3_row(x, k, a00, a01, a02, a11, a12, a22)
    return a00, a01, a02, a11, a12, a22


@njit(cache=True)
def _gram3_pair(x, s1, s2, length):
    """The chains of two blocks (rows s1.. and s2..) over their first `length` rows, side by
    side: 12 independent chains instead of 6 keep the FMA units busy (one chain alone waits
    for its previous FMA), each chain's operations and order as in `_gram3_rows`."""
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    b00 = b01 = b02 = b11 = b12 = b22 = 0.0
    for k in range(length):
        a00, a01, a02, a11, a12, a22 = _gram3_row(x, s1 + k, a00, a01, a02, a11, a12, a22)
        b00, b01, b02, b11, b12, b22 = _gram3_row(x, s2 + k, b00, b01, b02, b11, b12, b22)
    return (a00, a01, a02, a11, a12, a22), (b00, b01, b02, b11, b12, b22)


@njit(cache=True, inline="always")
def _add_upper3(out, c):
    out[0, 0] += c[0]
    out[0, 1] += c[1]
    out[0, 2] += c[2]
    out[1, 1] += c[3]
    out[1, 2] += c[4]
    out[2, 2] += c[5]


@njit(cache=True)
def _gram3(theta, out, q):
    """`gram_loop` of a C-contiguous 3-column Theta: the blocks two at a time (`_gram3_pair`,
    the longer one's last rows after), their sums added to `out` in block order."""
    d = theta.shape[0]
    x = theta.reshape(-1)
    start = 0
    while start < d:
        middle = _block_end(start, d, q)
        if middle == d:  # a last block alone
            _add_upper3(out, _gram3_rows(x, start, d, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            break
        end = _block_end(middle, d, q)
        common = min(middle - start, end - middle)
        (a00, a01, a02, a11, a12, a22), (b00, b01, b02, b11, b12, b22) = _gram3_pair(
            x, start, middle, common)
        _add_upper3(out, _gram3_rows(x, start + common, middle, a00, a01, a02, a11, a12, a22))
        _add_upper3(out, _gram3_rows(x, middle + common, end, b00, b01, b02, b11, b12, b22))
        start = end


@njit(cache=True)
def gram_loop(theta, out, q):
    """`gram` as loops (see above)."""
    d, n = theta.shape
    out[:, :] = 0.0
    if n == 3:
        _gram3(theta, out, q)
    else:
        start = 0
        while start < d:
            end = _block_end(start, d, q)
            for i in range(n):
                for j in range(i, n):
                    acc = 0.0
                    for k in range(start, end):
                        acc = fma(theta[k, i], theta[k, j], acc)
                    out[i, j] += acc
            start = end
    for i in range(n):
        for j in range(i + 1, n):
            out[j, i] = out[i, j]


@njit(cache=True)
def mat_mat_rows(a, b, out):
    """`mat_mat_loop` for C-contiguous a (d, K) and out (d, N): with K = N = 3 over the flat
    buffers, which LLVM vectorizes across rows (the 2-D indexing it did not: 5.0 -> 2.7 us for
    3460 rows), the same operations per entry."""
    d, k = a.shape
    if not (k == 3 and b.shape[1] == 3):
        mat_mat_loop(a, b, out)
        return
    x, y = a.reshape(-1), out.reshape(-1)
    b00, b01, b02 = b[0, 0], b[0, 1], b[0, 2]
    b10, b11, b12 = b[1, 0], b[1, 1], b[1, 2]
    b20, b21, b22 = b[2, 0], b[2, 1], b[2, 2]
    for r in range(d):
        x0, x1, x2 = x[3 * r], x[3 * r + 1], x[3 * r + 2]
        y[3 * r] = 0.0 + fma(x2, b20, fma(x1, b10, fma(x0, b00, 0.0)))
        y[3 * r + 1] = 0.0 + fma(x2, b21, fma(x1, b11, fma(x0, b01, 0.0)))
        y[3 * r + 2] = 0.0 + fma(x2, b22, fma(x1, b12, fma(x0, b02, 0.0)))


@njit(cache=True)
def mat_mat_loop(a, b, out):
    """out (d, N) = a (d, K) @ b (K, N), K small (one block), as loops (see above)."""
    d, k = a.shape
    n = b.shape[1]
    if k == 3 and n == 3:
        b00, b01, b02 = b[0, 0], b[0, 1], b[0, 2]
        b10, b11, b12 = b[1, 0], b[1, 1], b[1, 2]
        b20, b21, b22 = b[2, 0], b[2, 1], b[2, 2]
        for r in range(d):
            x0, x1, x2 = a[r, 0], a[r, 1], a[r, 2]
            out[r, 0] = 0.0 + fma(x2, b20, fma(x1, b10, fma(x0, b00, 0.0)))
            out[r, 1] = 0.0 + fma(x2, b21, fma(x1, b11, fma(x0, b01, 0.0)))
            out[r, 2] = 0.0 + fma(x2, b22, fma(x1, b12, fma(x0, b02, 0.0)))
        return
    for r in range(d):
        for c in range(n):
            acc = 0.0
            for m in range(k):
                acc = fma(a[r, m], b[m, c], acc)
            out[r, c] = 0.0 + acc


@njit(cache=True)
def _loops_match(theta, step, q):
    d, n = theta.shape
    g_blas, g_loop = np.empty((n, n)), np.empty((n, n))
    gram(theta, g_blas)
    gram_loop(theta, g_loop, q)
    m_blas, m_loop = np.empty((d, n)), np.empty((d, n))
    mat_mat(theta, False, step, False, m_blas, d, n, n)
    mat_mat_rows(theta, step, m_loop)
    s_blas, s_loop = np.empty((n, n)), np.empty((n, n))
    mat_mat(step.T.copy(), True, step, False, s_blas, n, n, n)  # column-major left operand
    mat_mat_loop(step, step, s_loop)
    return ((g_blas == g_loop).all() and (m_blas == m_loop).all()
            and (s_blas == s_loop).all())


@functools.lru_cache(maxsize=64)
def loop_plan(d: int, n: int, trials: int = 64) -> int:
    """The GEMM_Q for which `gram_loop` and `mat_mat_loop` give numpy's bits on Theta shapes
    (d, N) (random trials over many magnitudes), or 0: call BLAS."""
    rng = np.random.default_rng(d * 1000 + n)
    cases = [(rng.standard_normal((d, n)) * 10.0 ** rng.integers(-8, 8),
              rng.standard_normal((n, n))) for _ in range(trials)]
    for q in (384, 256, 320, 512, 192, 128, 640, 96, 64):
        if all(_loops_match(theta, step, q) for theta, step in cases):
            return q
    return 0


def check(seed: int = 0) -> None:
    """Raise NativeUnavailable unless every binding gives numpy's and scipy's exact bits."""
    from scipy.linalg.lapack import dsyev

    rng = np.random.default_rng(seed)
    problems = []
    for trial in range(40):
        f, n, a = 5 + trial % 7 * 17, 2 + trial % 3, 3 + trial % 2
        theta = rng.standard_normal((f * a, n)) * 10.0 ** rng.integers(-6, 6)
        phi = rng.standard_normal(f) if trial % 2 else (rng.random(f) < 0.3) * 1.0
        t2 = theta.reshape(f, a * n)
        out = np.empty(a * n)
        vec_mat(phi, t2, out)
        problems += ["gemv"] * (not np.array_equal(out, phi @ t2))
        g = np.empty((n, n))
        gram(theta, g)
        problems += ["syrk"] * (not np.array_equal(g, theta.T @ theta))
        values, vectors, info = dsyev(g)
        mine_w, mine_v = np.empty(n), np.empty(n * n)
        mine_info = syev(g, mine_w, mine_v, np.empty(3 * n - 1), np.zeros(3, np.int32),
                         np.array([ord("V"), ord("U")], np.uint8))
        problems += ["dsyev"] * (not (np.array_equal(mine_w, values) and mine_info == info
                                      and np.array_equal(mine_v, vectors.T.reshape(-1))))
        values, vectors = np.linalg.eigh(g)
        mine_info = syevd(g, mine_w, mine_v)
        problems += ["dsyevd"] * (not (np.array_equal(mine_w, values) and mine_info == 0
                                       and np.array_equal(mine_v, vectors.reshape(-1))))
        w = vectors * rng.random(n)
        for w_f in (False, True):
            left = np.asfortranarray(w) if w_f else np.ascontiguousarray(w)
            step = np.empty((n, n))
            # a Fortran-ordered operand X is passed as the C-ordered buffer of X.T
            mat_mat(left.T.copy() if w_f else left, w_f, vectors, True, step, n, n, n)
            problems += ["gemm"] * (not np.array_equal(step, left @ vectors.T))
        mixed = np.empty_like(theta)
        mat_mat(theta, False, step, False, mixed, f * a, n, n)
        problems += ["gemm"] * (not np.array_equal(mixed, theta @ step))
        z = -0.5 * rng.standard_normal(f) ** 2 * 30.0
        e = np.empty(f)
        exp_into(z, e, np.zeros(5, np.int64))
        problems += ["exp"] * (not np.array_equal(e, np.exp(z)))
        s = rng.standard_normal(1 + trial % 20 + trial // 20 * 300)
        problems += ["sum"] * bool(numpy_sum(s) != s.sum())
    if problems:
        raise NativeUnavailable(
            "compiled routines differ from numpy's: " + ", ".join(sorted(set(problems))))
