"""Small CasADi helpers shared by simulation and linearisation: model symbols and a function cache."""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import casadi as ca

from tmscal.models.protocol import Model

CACHE_SIZE = 64
_cache: OrderedDict = OrderedDict()


def symbols(model: Model) -> list:
    """Symbols ``[x, u, d, p]`` sized for ``model``: SX where ``f`` and ``h`` evaluate on SX
    (SX functions evaluate several times faster), MX otherwise, or when the model asks for MX
    with ``meta["symbolic"] = "MX"`` (a model whose right-hand side calls vector-heavy functions,
    such as a kernel regressor over hundreds of centres, which SX would expand into scalars)."""
    sizes = (model.nx, model.nu, model.nd, len(model.params))
    if model.meta.get("symbolic") == "MX":
        return [ca.MX.sym(n, k) for n, k in zip("xudp", sizes)]
    sx = [ca.SX.sym(n, k) for n, k in zip("xudp", sizes)]
    try:
        model.f.call(sx)
        model.h.call(sx)
        return sx
    except RuntimeError:
        return [ca.MX.sym(n, k) for n, k in zip("xudp", sizes)]


def fingerprint(fn: ca.Function) -> str:
    """A content hash of ``fn`` (its serialisation), memoised on the object.

    Two models built from the same expressions share a fingerprint, so a plant rebuilt per case
    (with its parameters as the ``p`` input) reuses the compiled functions. A function that
    cannot be serialised falls back to its ``id``.
    """
    fp = getattr(fn, "_tmscal_fingerprint", None)
    if fp is None:
        try:
            fp = hashlib.sha1(fn.serialize().encode()).hexdigest()
        except RuntimeError:
            fp = f"id:{id(fn)}"
        fn._tmscal_fingerprint = fp
    return fp


def cached(key: tuple, model: Model, build):
    """``build()`` once per ``key`` and the content of ``model.f`` and ``model.h``; a bounded LRU cache.

    The entry holds ``f`` and ``h``, so an ``id`` fingerprint cannot be reused while it lives.
    """
    full_key = (fingerprint(model.f), fingerprint(model.h)) + tuple(key)
    hit = _cache.get(full_key)
    if hit is not None:
        _cache.move_to_end(full_key)
        return hit[-1]
    fn = build()
    _cache[full_key] = (model.f, model.h, fn)
    if len(_cache) > CACHE_SIZE:
        _cache.popitem(last=False)
    return fn
