"""Pick the Mitsuba variant and register the project's plugins for it.

This is the one place in the code base that names a variant. It also checks,
before Dr.Jit's LLVM backend starts, that a usable LLVM shared library
(version >= 17) is present: Dr.Jit 1.5 aborts the whole process with
"Cannot select: fminimum" when only LLVM 15/16 is found.

``python -m optical_models.variant --ensure-llvm`` is the set-up step used by
the Makefile: it installs ``libllvm19`` with apt-get when run as root on
Debian/Ubuntu and otherwise stops with a message saying what to install.
"""
import glob
import importlib
import os
import pkgutil
import re
import shutil
import subprocess
import sys

DEFAULT_VARIANT = "llvm_ad_rgb"
MIN_LLVM = 17
_LLVM_HINT = ("Dr.Jit 1.5 needs LLVM >= %d as a shared library. On Debian/Ubuntu run "
              "'apt-get update && apt-get install -y libllvm19' (as root), or set "
              "DRJIT_LIBLLVM_PATH to a libLLVM.so of version >= %d." % (MIN_LLVM, MIN_LLVM))

# Modules of optical_models that register Mitsuba plugins; every module of the
# `integrators` package that defines register() is added automatically.
PLUGIN_MODULES = ("optical_models.plugins.phase", "optical_models.plugins.medium")

_registered = set()


class VariantError(RuntimeError):
    """An unknown or unavailable Mitsuba variant, or no usable LLVM."""


def _llvm_version(path):
    m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", os.path.basename(path))
    return int(m.group(1)) if m else 0


def find_libllvm():
    """Path of the newest libLLVM shared library >= MIN_LLVM, or None."""
    pinned = os.environ.get("DRJIT_LIBLLVM_PATH")
    if pinned:
        return pinned if os.path.exists(pinned) else None
    roots = ["/usr/lib", "/usr/lib64", "/usr/local/lib", "/opt/homebrew/opt/llvm/lib"]
    found = []
    for root in roots:
        for pattern in ("libLLVM*.so*", "*/libLLVM*.so*", "llvm-*/lib/libLLVM*.so*"):
            found += glob.glob(os.path.join(root, pattern))
    found = [p for p in found if _llvm_version(p) >= MIN_LLVM]
    return max(found, key=_llvm_version) if found else None


def ensure_llvm(install=False):
    """Return a usable libLLVM path; install libllvm19 first if allowed."""
    path = find_libllvm()
    if path or not install:
        return path
    if os.name == "posix" and os.geteuid() == 0 and shutil.which("apt-get"):
        print("optical-models: installing libllvm19 with apt-get (Dr.Jit needs LLVM >= 17)")
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        subprocess.run(["apt-get", "update", "-qq"], check=True, env=env)
        subprocess.run(["apt-get", "install", "-y", "-qq", "libllvm19"], check=True, env=env)
        return find_libllvm()
    return None


def _register_plugins(mi):
    names = list(PLUGIN_MODULES)
    import integrators
    names += ["integrators." + m.name for m in pkgutil.iter_modules(integrators.__path__)]
    for name in names:
        module = importlib.import_module(name)
        if name in sys.modules and getattr(module, "_om_variant", None) not in (None, mi.variant()):
            module = importlib.reload(module)  # classes are bound to the variant at import
        if hasattr(module, "register"):
            module.register()
            module._om_variant = mi.variant()


def use(variant=None):
    """Set the Mitsuba variant and register every plugin of the project for it.

    ``variant`` defaults to $OPTICAL_MODELS_VARIANT, then ``llvm_ad_rgb``.
    Idempotent: calling it again with the same variant does nothing.
    Returns the variant name.
    """
    variant = variant or os.environ.get("OPTICAL_MODELS_VARIANT") or DEFAULT_VARIANT
    if variant.startswith("llvm_") and not find_libllvm():
        raise VariantError("variant %r: no LLVM >= %d shared library found. %s"
                           % (variant, MIN_LLVM, _LLVM_HINT))
    if variant.startswith("llvm_") and "DRJIT_LIBLLVM_PATH" not in os.environ:
        os.environ["DRJIT_LIBLLVM_PATH"] = find_libllvm()
    import mitsuba as mi
    if variant not in mi.variants():
        raise VariantError("unknown Mitsuba variant %r; available: %s"
                           % (variant, ", ".join(mi.variants())))
    if not variant.endswith(("_rgb", "_mono", "_spectral")) or not ("_ad_" in variant):
        raise VariantError("variant %r is not supported: optical-models needs a differentiable "
                           "JIT variant (llvm_ad_* or cuda_ad_*, unpolarized)" % variant)
    if mi.variant() == variant and variant in _registered:
        return variant
    try:
        mi.set_variant(variant)
    except Exception as e:  # e.g. cuda_* without a GPU
        raise VariantError("Mitsuba variant %r is not available here: %s" % (variant, e)) from e
    _register_plugins(mi)
    _registered.add(variant)
    return variant


def _main(argv):
    if "--ensure-llvm" in argv:
        path = ensure_llvm(install=True)
        if not path:
            sys.exit("optical-models: no usable LLVM found. " + _LLVM_HINT)
        print("optical-models: using LLVM at %s" % path)


if __name__ == "__main__":
    _main(sys.argv[1:])
