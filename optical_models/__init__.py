"""optical-models: Nelson Max's optical models for direct volume rendering,
as differentiable Mitsuba 3 / Dr.Jit integrators.

    import optical_models as om
    om.use()                                  # llvm_ad_rgb unless told otherwise
    vol = om.load_volume("neghip.nhdr")
    scene = mi.load_dict(om.scene_for_volume(vol, model="dvr_emission_absorption"))

Nothing here imports Mitsuba until it is needed, so that ``use()`` can check
LLVM and pick the variant first.
"""
from .variant import use, VariantError

__version__ = "0.1.0"

_LAZY = {
    "load_volume": ("optical_models.io.volumes", "load_volume"),
    "save_volume": ("optical_models.io.volumes", "save_volume"),
    "Volume": ("optical_models.io.volumes", "Volume"),
    "default_volume": ("optical_models.io.volumes", "default_volume"),
    "TransferFunction": ("optical_models.physics.transfer", "TransferFunction"),
    "scene_for_volume": ("optical_models.app.scene", "scene_for_volume"),
    "InputError": ("optical_models.errors", "InputError"),
}


def __getattr__(name):
    if name in _LAZY:
        import importlib
        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError("module 'optical_models' has no attribute %r" % name)
