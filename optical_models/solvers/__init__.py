"""Grid solvers for multiple scattering (eq15/eq16): zonal, discrete ordinates, P-N.

JAX's persistent compilation cache is kept under ~/.cache/optical-models/jax (beside Dr.Jit's
kernel cache in ~/.drjit) unless the caller configured one: a solve's compilation (sweeps, walks,
Krylov loops and ~100 small eager operations: 10-50 s at 16³-32³ on 2 cores) is then paid once per grid shape, not once per process.
"""
import pathlib

import jax

if jax.config.jax_compilation_cache_dir is None:
    jax.config.update("jax_compilation_cache_dir", str(pathlib.Path.home() / ".cache" / "optical-models" / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)   # the many small eager ops too
