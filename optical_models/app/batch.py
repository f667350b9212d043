"""Batch renders on Ray: ``optical-models render ... -o DIR/``, one image per task.

    optical-models render --volume smoke.nhdr --views 36 --workers 2 -o turntable/   # view_000.exr ...
    optical-models render a.xml b.xml -o out/                                        # a.exr b.exr
    optical-models render cube.xml -D sigma=0.5,1,2 -o sweep/             # sigma-0.5.exr sigma-1.exr ...

A task renders one scene (a scene XML with its $parameters, or a volume with the options of
``render --volume``) from its own sensor or, with ``--views N``, from one of the N directions of
the orbit the fit's ``--render-targets`` uses (``fitting/views.py``: ``orbit_views`` framed by
``orbit_sensors``, around the volume's box, or the bounding box of an XML scene at its sensor's
film size and sample count). The tasks are every scene x every sweep point x every view, named
by the parts that vary: the scene file's stem when there are several scenes, ``NAME-VALUE`` for
each swept $parameter (a character other than a letter, digit, ``.``, ``+`` or ``-`` becomes
``_``), ``view_NNN`` for the orbit; one scene with neither is named by its stem. Names that
would collide get the task's index in front (``003_cube``). In batch mode a comma in a ``-D``
value separates sweep values, so an RGB value is written with spaces (``-D c="0.5 0.5 0.5"``).

Each worker (``optical_models.cluster``) builds its scene from that plain description (scenes do
not pickle) and keeps it for its next task on the same scene; another scene drops it and flushes
Dr.Jit's kernel and malloc caches first (a process rendering many scenes can hang in the JIT,
Mitsuba #1533). Every task renders seed 0, the seed of a single ``optical-models render``, with
``render.render``'s passes split by sample count only (4, 4, then the rest, never by timing), so
an image does not depend on which worker made it or how fast: ``--workers 1`` and ``--workers
2`` give the same images. Paths are made absolute on this machine; on a cluster every node must
see them at the same place. The driver writes each image as it arrives (EXR through
``io/imageio.write_image``, atomic); a failed task is reported by name and the others are written.
"""
import itertools
import json
import os
import pathlib
import re
import time

from optical_models.errors import InputError

_built = {}   # this worker process's scene: {"key": description, "scene": ..., "box": ..., "where": ...}


def volume_spec(path, model, transfer_function=None, width=None, height=None, spp=None, **load):
    """The description of a generated scene around a volume file (``load``: ``load_volume``'s options)."""
    return {"volume": path, "model": model, "load": load, "width": width or 256, "height": height or 256,
            "spp": spp, "transfer_function": transfer_function}


def build_scene(spec):
    """(scene, bounding box (lo, hi), name for messages) from a scene description:
    ``{"xml": path, "defines": {...}}`` or a ``volume_spec``."""
    import mitsuba as mi
    from optical_models.io.scenes import load_scene, mitsuba_error
    if "xml" in spec:
        scene = load_scene(spec["xml"], spec.get("defines"))
        box = scene.bbox()
        return scene, (list(box.min), list(box.max)), spec["xml"]
    from optical_models.app.scene import scene_for_volume
    from optical_models.io.volumes import load_volume
    from optical_models.physics.transfer import TransferFunction
    vol = load_volume(spec["volume"], **spec["load"])
    tf = spec["transfer_function"]
    tf = TransferFunction.from_json(tf) if tf else TransferFunction.for_volume(vol)
    scene_dict = scene_for_volume(vol, transfer_function=tf, model=spec["model"], width=spec["width"],
                                  height=spec["height"], spp=spec["spp"])
    try:
        return mi.load_dict(scene_dict), vol.bbox, spec["volume"]
    except RuntimeError as e:
        raise mitsuba_error(e, "%s: cannot build scene" % spec["volume"]) from None


def _orbit_sensor(scene, box, view, where):
    """The orbit sensor looking along ``view`` at ``box``, with the film size and spp of the scene's sensor."""
    from types import SimpleNamespace
    from optical_models.fitting.views import orbit_sensors
    if not scene.sensors():
        raise InputError("%s: the scene has no sensor; --views takes its film size and spp from it" % where)
    own = scene.sensors()[0]
    width, height = (int(n) for n in own.film().crop_size())
    return orbit_sensors(SimpleNamespace(bbox=box), [view], width, height, own.sampler().sample_count())[0]


def render_task(scene, view=None, integrator=None, spp=None, budgets=None):
    """In a worker: render one task (see the module docstring); returns the image [h, w, C] float32."""
    import drjit as dr
    from optical_models.app import render
    from optical_models.io import transfer_json
    budgets = dict(budgets or {})
    if budgets.get("max_tf_points"):
        transfer_json.MAX_POINTS = budgets["max_tf_points"]
    key = json.dumps(scene, sort_keys=True)
    if _built.get("key") != key:
        _built.clear()
        dr.flush_kernel_cache()
        dr.flush_malloc_cache()
        built, box, where = build_scene(scene)
        _built.update(key=key, scene=built, box=box, where=where)
    try:
        sensor = _orbit_sensor(_built["scene"], _built["box"], view, _built["where"]) if view is not None else None
        integrators = _built.setdefault("integrators", {})   # kept with the scene (a grid solver keeps its solve)
        if integrator and integrator not in integrators:
            integrators[integrator] = render.make_integrator(integrator)
        image, _ = render.render(_built["scene"], integrator=integrators.get(integrator), spp=spp, seed=0,
                                 progress=False, sensor=sensor, where=_built["where"],
                                 max_hours=budgets.get("max_hours"), max_pixels=budgets.get("max_pixels"))
    except BaseException:
        _built.clear()   # a retry builds the scene again
        raise
    return image


def sweep(defines):
    """``[{name: value}, ...]``: every combination of the comma-separated values of ``defines``."""
    names = list(defines)
    values = []
    for name in names:
        vs = [v.strip() for v in str(defines[name]).split(",")]
        if any(not v for v in vs):
            raise InputError("-D %s=%s: an empty value in the sweep" % (name, defines[name]))
        values.append(vs)
    return [dict(zip(names, combo)) for combo in itertools.product(*values)]


def _safe(text):
    return re.sub(r"[^A-Za-z0-9.+-]", "_", text)


def plan(scenes, defines=None, views=None, integrator=None, spp=None, budgets=None):
    """``{name: render_task keyword arguments}`` for scene descriptions ``scenes`` ({stem: spec}),
    the sweep of ``defines`` (XML scenes) and an orbit of ``views`` directions."""
    from optical_models.fitting.views import orbit_views
    points = sweep(defines or {})
    swept = [n for n in (defines or {}) if len(set(p[n] for p in points)) > 1]
    directions = [None] if not views else [[float(x) for x in v] for v in orbit_views(views)]
    tasks = []
    for (stem, spec), point, (i, view) in itertools.product(scenes.items(), points, enumerate(directions)):
        parts = ([stem] if len(scenes) > 1 else []) + ["%s-%s" % (n, point[n]) for n in swept]
        parts += ["view_%03d" % i] if view is not None else []
        if "xml" in spec:
            spec = dict(spec, defines=dict(spec.get("defines") or {}, **point))
        tasks.append(("_".join(_safe(p) for p in parts) or _safe(stem),
                      dict(scene=spec, view=view, integrator=integrator, spp=spp, budgets=budgets)))
    names = [name for name, _ in tasks]
    if len(set(names)) < len(names):
        tasks = [("%03d_%s" % (i, name), kwargs) for i, (name, kwargs) in enumerate(tasks)]
    return dict(tasks)


def xml_specs(paths):
    """{stem: scene description} of scene XML paths (each checked to be a regular file)."""
    from optical_models.io.files import regular_file
    stems = [pathlib.Path(p).stem for p in paths]
    keys = stems if len(set(stems)) == len(stems) else ["%03d_%s" % (i, s) for i, s in enumerate(stems)]
    return {k: {"xml": str(regular_file(p, "scene file").resolve())} for k, p in zip(keys, paths)}


def check_folder(path):
    """The batch output folder ``-o DIR/`` as a Path, checked before any work: not a file, not an image
    name, its parent present."""
    folder = pathlib.Path(os.fsdecode(path))
    if (folder.exists() and not folder.is_dir()) or (not folder.exists() and folder.suffix.lower() in (".exr", ".png")):
        raise InputError("%s: a batch render (--views, --workers, --address, several scenes) writes one image per "
                         "task into a folder; give -o DIR/" % folder)
    if not folder.parent.is_dir():
        raise InputError("%s: the parent folder %s does not exist" % (folder, folder.parent))
    return folder


def output_folder(path):
    """``check_folder``, then the folder made if missing and probed for writing."""
    from optical_models.io.files import check_output_path
    folder = check_folder(path)
    try:
        folder.mkdir(exist_ok=True)
    except OSError as e:
        raise InputError("%s: the output folder cannot be made (%s)" % (folder, os.strerror(e.errno))) from None
    check_output_path(folder / "view_000.exr", (".exr",), "image")
    return folder


def run(tasks, folder, workers=1, address=None, progress=True, variant=None):
    """Render ``tasks`` on Ray into ``folder/NAME.exr`` (made once Ray runs); returns
    ({name: path}, {name: Failure}, seconds)."""
    from optical_models import cluster
    from optical_models.io.imageio import write_image
    t0 = time.perf_counter()
    cluster.start(address)
    folder = output_folder(folder)

    def write(name, image):
        return write_image(pathlib.Path(folder) / (name + ".exr"), image)
    written, failures = cluster.run_tasks(render_task, tasks, workers=workers, retries=1, variant=variant,
                                          desc="render", progress=progress, on_result=write)
    return written, failures, time.perf_counter() - t0
