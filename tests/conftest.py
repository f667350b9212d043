import os
import pathlib

import pytest

import optical_models as om
from optical_models import data

om.use()

# JAX's compilation cache on disk, beside Dr.Jit's kernel cache (~/.drjit): the grid solvers' adjoints
# compile a few hundred small XLA programs, which a warm run then reads back instead of compiling.
import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", str(pathlib.Path.home() / ".cache" / "optical-models" / "jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
# XLA's optimisation passes off for the whole suite: its JAX work is compile-bound (small grids, hundreds
# of small programs). Measured cold on test_solvers, _harmonics, _ordinates, _grid_slab and
# _grid_integrators: 257 s -> 194 s. The package itself runs with them on.
jax.config.update("jax_disable_most_optimizations", True)

# The big volumes of the project's data catalogue: only benchmarks need them, and the one test that
# checks presets against them skips (with this path in its reason) when they are absent.
SHARED_DATA = pathlib.Path(os.environ.get("OPTICAL_MODELS_DATA",
                                          pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_dir():
    """The volumes shipped in the package (optical_models/data): bucky, neghip, headsq, smoke 2x."""
    return data.DIR


@pytest.fixture(scope="session")
def shared_data_dir():
    """The full data catalogue (the big volumes); skips, naming the path, where it is absent."""
    if not (SHARED_DATA / "README.md").is_file():
        pytest.skip("big volumes not present: %s (set OPTICAL_MODELS_DATA)" % SHARED_DATA)
    return SHARED_DATA
