"""The JAX versions the program cache was validated with (granjax._jax_compat)."""

import jax
import jaxlib

from granjax import _jax_compat


def test_the_installed_jax_is_one_the_program_cache_was_tested_with():
    """Fails when JAX moves past the tested releases: re-run tests/test_cache.py with the new
    version (serialised executables that load and run in a later process, LAPACK after a load,
    JAX's persistent cache), then add it to ``_jax_compat.TESTED``. Until then the cache is off
    and every program is a plain jax.jit compile (tested in test_cache.py)."""
    assert _jax_compat.cache_applies(), (jax.__version__, jaxlib.__version__, _jax_compat.TESTED)


def test_prepare_lapack_is_idempotent_and_public():
    _jax_compat.prepare_lapack()
    _jax_compat.prepare_lapack()
    assert _jax_compat._lapack_ready
