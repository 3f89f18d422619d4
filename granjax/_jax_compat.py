"""The JAX versions the program cache was tested with, and its one workaround.

granjax's program cache (:mod:`granjax._cache`) uses public JAX only: ``jax.jit(fn).lower(*args)
.compile()`` and ``jax.experimental.serialize_executable``. Two facts of jaxlib 0.10 shape it:

* **LAPACK after a load.** jaxlib's CPU LAPACK kernels find their routines only once
  jaxlib's LAPACK module is initialised, which JAX does when it *lowers* a LAPACK operation. An
  executable loaded with ``deserialize_and_load`` was never lowered in this process, so it would
  call uninitialised kernels. :func:`prepare_lapack` lowers one small LAPACK operation
  (``jnp.linalg.qr`` of a 2x2 matrix, public API) before such an executable is loaded.
* **JAX's own persistent compilation cache.** An executable that JAX's persistent cache served
  serialises without its kernels (jaxlib 0.10.2, CPU); an entry written from it fails in the
  next process. granjax never switches that cache on. Where the user has, a compile that the
  cache served is recognised by JAX's public monitoring event
  ``/jax/compilation_cache/cache_hits`` (recorded in the compiling thread, :func:`served`), and
  only that executable is not written; a fresh compile is. Without the monitoring API, no entry
  is written while that cache is on (:func:`can_serialize`).

Where the installed JAX is not one of :data:`TESTED` the program cache is off and every program
is a plain ``jax.jit`` compile in memory (:func:`cache_applies`); ``tests/test_jax_compat.py``
fails when the installed version moves, so that the cache is re-validated, not silently assumed.
"""

from __future__ import annotations

import threading

__all__ = ["TESTED", "cache_applies", "can_serialize", "prepare_lapack", "served"]

#: ``major.minor`` of the JAX releases whose serialised executables were tested to load and run
#: in a later process (tests/test_cache.py)
TESTED = ("0.10",)

_lapack_lock = threading.Lock()
_lapack_ready = False


def _minor(version: str) -> str:
    return ".".join(version.split(".")[:2])


def cache_applies() -> bool:
    """Whether executables are kept on disk with this JAX (else: plain ``jax.jit``, in memory)."""
    import jax
    import jaxlib

    return _minor(jax.__version__) in TESTED and _minor(jaxlib.__version__) in TESTED


def _persistent_cache_on() -> bool:
    import jax

    return bool(jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir)


_HIT = "/jax/compilation_cache/cache_hits"
_hits = threading.local()
_listening = False


def _listen() -> bool:
    """Register (once) a listener of JAX's persistent-cache hits, counted per thread."""
    global _listening
    if not _listening:
        try:
            from jax import monitoring

            def on_event(event, **kwargs):
                if event == _HIT:
                    _hits.n = getattr(_hits, "n", 0) + 1

            monitoring.register_event_listener(on_event)
            _listening = True
        except (ImportError, AttributeError):
            return False
    return True


class served:
    """``with served() as hit: exe = lowered.compile()``; then ``hit()`` says whether JAX's
    persistent cache served that compile in this thread (True where it cannot be told and the
    cache is on: then nothing is written)."""

    def __enter__(self):
        self._known = _listen()
        self._before = getattr(_hits, "n", 0)
        return self

    def __exit__(self, *exc):
        self._after = getattr(_hits, "n", 0)
        return False

    def __call__(self) -> bool:
        if not self._known:
            return _persistent_cache_on()
        return self._after > self._before


def can_serialize() -> bool:
    """Whether an executable compiled now may be written without knowing how it was compiled:
    not while JAX's persistent compilation cache is on. Reads JAX's configuration only."""
    return not _persistent_cache_on()


def prepare_lapack() -> None:
    """Initialise jaxlib's LAPACK kernels the public way: by lowering one LAPACK operation
    (once per process; a no-op off the CPU)."""
    global _lapack_ready
    if _lapack_ready:
        return
    import jax
    import jax.numpy as jnp

    with _lapack_lock:
        if not _lapack_ready:
            if jax.default_backend() == "cpu":
                jax.jit(jnp.linalg.qr).lower(jax.ShapeDtypeStruct((2, 2), jnp.float64))
            _lapack_ready = True
