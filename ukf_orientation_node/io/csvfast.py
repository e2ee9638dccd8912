"""Fast CSV text for float tables: every number with 17 significant digits, formatted with numpy.

Python's per-number formatting (``repr``, ``%``) costs about 1 us a number on the project's
machine, 20 s per million CSV rows of ``ukf_batch``; this formats a whole chunk with array
operations instead (about 20x faster). Each finite value with ``1e-28 <= |x| < 1e16`` is written
as ``[-]d.dddddddddddddddde[+-]XX`` (what ``'%.16e' % x`` gives), correctly rounded to 17
significant digits via an exact double-double product ``|x| * 10^k``, so it parses back to the
very same float64; zeros, NaN, infinities and values outside that range (rare) use ``repr``.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Bytes reserved per number (the longest ``repr`` of a float64 is 24 characters); unused ones are
#: a filler byte removed at the end.
FIELD = 24
_FILL = 0
_POW10 = np.array([10.0 ** i for i in range(23)])     # exact in float64
_SPLIT = 134217729.0                                   # 2^27 + 1 (Dekker)
_ZERO = ord("0")


def _split(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = _SPLIT * a
    hi = c - (c - a)
    return hi, a - hi


_POW10_HI, _POW10_LO = _split(_POW10)


def _two_prod(a: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """p, e with p + e == a * 10^k exactly (Dekker, 0 <= k <= 22; no overflow in the range used)."""
    b = _POW10[k]
    p = a * b
    ah, al = _split(a)
    bh, bl = _POW10_HI[k], _POW10_LO[k]
    e = ((ah * bh - p) + ah * bl + al * bh) + al * bl
    return p, e


def _scaled(a: np.ndarray, k: np.ndarray) -> np.ndarray:
    """round(a * 10^k) as int64 for 0 <= k <= 44 (a > 0), from an exact double-double product; a
    product just below 10^16 that rounds up to it gives 10^16 - 1 (the caller then takes one more
    digit)."""
    k1 = np.minimum(k, 22)
    h, lo = _two_prod(a, k1)
    two = np.flatnonzero(k > 22)           # |x| < 1e-6: a second exact step
    if two.size:
        k2 = k[two] - 22
        h2, l2 = _two_prod(h[two], k2)
        h[two], lo[two] = h2, l2 + lo[two] * _POW10[k2]
    f = np.floor(h)
    n = f.astype(np.int64) + np.rint((h - f) + lo).astype(np.int64)
    below = (n == 10 ** 16) & ((h < 1e16) | ((h == 1e16) & (lo < 0)))
    return np.where(below, 10 ** 16 - 1, n)


def _digits(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(fast mask, mantissa N with 10^16 <= N < 10^17, decimal exponent E) of |x| = N 10^(E-16)."""
    a = np.abs(x)
    fast = (a >= 1e-28) & (a < 1e16)       # False for NaN too
    if not fast.all():
        a = np.where(fast, a, 1.0)
    e = np.floor(np.log10(a)).astype(np.int64)
    n = _scaled(a, 16 - e)
    for _ in range(2):          # log10 may be off by one next to a power of ten; rounding may carry
        low, high = n < 10 ** 16, n >= 10 ** 17
        bad = np.flatnonzero(low | high)
        if not bad.size:
            break
        e[bad] += high[bad].astype(np.int64) - low[bad]
        n[bad] = _scaled(a[bad], 16 - e[bad])
    ok = (n >= 10 ** 16) & (n < 10 ** 17) & (e <= 16) & (e >= -28)
    return fast & ok, n, e


_TAB4 = np.array([list(b"%04d" % i) for i in range(10000)], dtype=np.uint8)


def _number_fields(x: np.ndarray) -> np.ndarray:
    """(len(x), FIELD) uint8: each number's text, padded with the filler byte."""
    fast, n, e = _digits(x)
    out = np.empty((x.size, FIELD), dtype=np.uint8)
    out[:, 0] = np.where(np.signbit(x), ord("-"), _FILL)
    d0, r = np.divmod(n, 10 ** 16)
    out[:, 1] = d0.astype(np.uint8) + _ZERO
    out[:, 2] = ord(".")
    g1, r = np.divmod(r, 10 ** 12)
    g2, r = np.divmod(r, 10 ** 8)
    g3, g4 = np.divmod(r.astype(np.int32), 10 ** 4)
    for i, g in enumerate((g1, g2, g3, g4)):
        out[:, 3 + 4 * i:7 + 4 * i] = _TAB4[g]
    out[:, 19] = ord("e")
    out[:, 20] = np.where(e < 0, ord("-"), ord("+"))
    ae = np.abs(e).astype(np.uint8)
    out[:, 21] = ae // 10 + _ZERO
    out[:, 22] = ae % 10 + _ZERO
    out[:, 23] = _FILL
    for i in np.flatnonzero(~fast):     # zeros, non-finite and out-of-range values: repr
        text = repr(float(x[i])).encode()
        out[i, :] = _FILL
        out[i, :len(text)] = np.frombuffer(text, dtype=np.uint8)
    return out


def format_rows(floats: np.ndarray, flags: np.ndarray | None = None, newline: bytes = b"\r\n") -> bytes:
    """CSV rows of ``floats`` (T, m) then ``flags`` (T, j) written as 0/1, comma-separated, each row
    ending with ``newline`` (``\\r\\n``: what the ``csv`` module writes)."""
    floats = np.asarray(floats, dtype=np.float64)
    rows, m = floats.shape
    if rows == 0:
        return b""
    flags = np.zeros((rows, 0), bool) if flags is None else np.asarray(flags).reshape(rows, -1)
    j = flags.shape[1]
    nl = np.frombuffer(newline, dtype=np.uint8)
    width = m * (FIELD + 1) + 2 * j + (len(nl) - 1)
    buf = np.full((rows, width), _FILL, dtype=np.uint8)
    fields = _number_fields(floats.ravel()).reshape(rows, m, FIELD)
    cells = buf[:, :m * (FIELD + 1)].reshape(rows, m, FIELD + 1)
    cells[:, :, :FIELD] = fields
    cells[:, :, FIELD] = ord(",")
    pos = m * (FIELD + 1)
    for c in range(j):
        buf[:, pos] = np.where(flags[:, c] != 0, ord("1"), ord("0"))
        buf[:, pos + 1] = ord(",")
        pos += 2
    last = pos - 1 if j else m * (FIELD + 1) - 1      # the last separator becomes the newline
    buf[:, last:last + len(nl)] = nl
    flat = buf.ravel()
    return flat[flat != _FILL].tobytes()


def header(columns: Sequence[str]) -> bytes:
    """The header line as the ``csv`` module writes plain column names."""
    return (",".join(columns) + "\r\n").encode()
