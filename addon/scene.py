"""Build, frame and render a two-person scene headless: the logic behind ``intercmdm demo``.

bpy logic only (no UI, no torch): ``intercmdm_core/cli/demo.py`` imports this module inside its command
(``intercmdm_core`` itself never imports bpy at module level), scripts and the add-on may use it too.

    from addon import scene as sc
    sc.new_scene()
    demo = sc.build_demo_scene(motion.joints, motion.boundaries, motion.captions, rig="mannequin")
    sc.setup_workbench(demo.scene, 640, 360)
    sc.render_stills(demo.scene, sc.sheet_frames(demo.frame_start, demo.frame_end, 8), "out/frames")

What :func:`build_demo_scene` makes (all plain datablocks, no operators except Rigify's metarig):

- two people: the bundled mannequins (``addon/mannequin.py``, bone map ``mannequin``) or Rigify human
  metarigs (``rig="rigify"``, bone map ``rigify_metarig``) each with a simple body skinned to the
  metarig's bones (the mannequin's rounded pieces, built on the metarig's own rest joints), since
  render engines never draw armatures; person 1 blue, person 2 orange (``PERSON_COLORS``);
- the motion baked onto them with ``retarget.retarget_pair`` as actions ``<take>_P1`` / ``<take>_P2``
  from ``start_frame``, both armature objects at the world origin (so the armature space that
  Blender's BVH exporter writes is the world);
- a ground plane at ``z = 0`` under everything, a sun light (for Eevee/Cycles users; Workbench uses
  its studio light and the scene's shadow direction), a camera that tracks both bodies through the
  take (:func:`track_camera`: aimed at the centre of the two deformed body meshes' bounding boxes,
  sampled every third frame, at the distance their spread needs, smoothed over a second), the frame
  range of the take at 30 fps, and one timeline marker per segment at its first frame, named after
  its caption.

Rendering is Workbench (``render.render(write_still=True)`` / ``animation=True``; ``render.opengl`` does
not work headless): :func:`render_stills` writes PNG frames, :func:`render_video` an MP4 through
Blender's FFMPEG output (:func:`has_ffmpeg`), :func:`load_rgba` / :func:`save_rgba` read and write
images through ``bpy.data.images`` (there is no PIL).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import bpy

from . import mannequin as _mq
from . import retarget as _rt

__all__ = ["RIGS", "DemoScene", "new_scene", "add_person", "build_demo_scene", "add_caption_markers",
           "add_ground", "add_sun", "frame_camera", "track_camera", "body_bounds", "setup_workbench", "has_ffmpeg",
           "render_stills", "render_video", "sheet_frames", "load_rgba", "save_rgba", "enable_addon"]

#: rig name -> bone-map preset
RIGS = {"mannequin": _mq.BONE_MAP, "rigify": "rigify_metarig"}
FPS = 30
#: background (world) and ground colours, linear RGB
WORLD_COLOR = (0.80, 0.83, 0.87)
GROUND_COLOR = (0.50, 0.51, 0.52, 1.0)
#: side-by-side rest placement of the two people before the motion is baked (x, metres)
_REST_X = (-0.6, 0.6)


@dataclass
class DemoScene:
    scene: object
    people: tuple
    bone_maps: tuple
    actions: tuple
    camera: object
    frame_start: int
    frame_end: int
    markers: list = field(default_factory=list)   # [(frame, name)]

    @property
    def num_frames(self) -> int:
        return self.frame_end - self.frame_start + 1


def enable_addon(module: str) -> None:
    """Enable one of Blender's bundled add-ons (``rigify``, ``io_anim_bvh``, ...) if it is not on;
    a clear ``RuntimeError`` if this Blender does not ship it."""
    import addon_utils
    if addon_utils.check(module)[1]:
        return
    try:
        mod = addon_utils.enable(module, default_set=True, handle_error=None)
    except Exception as exc:  # noqa: BLE001 - the add-on's own import error
        raise RuntimeError(f"cannot enable Blender's {module!r} add-on: {exc}") from None
    if mod is None and not addon_utils.check(module)[1]:
        raise RuntimeError(f"this Blender has no {module!r} add-on")


#: Rigify's module: bundled with Blender ("rigify", 4.2 to 5.0), or from extensions.blender.org
RIGIFY_MODULES = ("rigify", "bl_ext.blender_org.rigify")


def ensure_rigify() -> None:
    """Make the Rigify metarig operator available (Rigify may already be registered by an earlier
    enable in this process even when addon_utils says it is off: checking the operator avoids a
    second registration)."""
    if hasattr(bpy.types, "OBJECT_OT_armature_human_metarig_add"):
        return
    problems = []
    for module in RIGIFY_MODULES:
        try:
            enable_addon(module)
        except RuntimeError as exc:
            problems.append(str(exc))
            continue
        if hasattr(bpy.types, "OBJECT_OT_armature_human_metarig_add"):
            return
    raise RuntimeError("the Rigify add-on is not available (" + "; ".join(problems) + ")")


def new_scene(fps: int = FPS):
    """Start from an empty factory scene (no cube, camera or light) at ``fps``; returns the scene."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = int(fps)
    scene.render.fps_base = 1.0
    return scene


# ----------------------------------------------------------------------------- people

def _rigify_person(name: str, color, location):
    """A Rigify human metarig named ``name`` with a body mesh skinned to its mapped bones."""
    ensure_rigify()
    view_layer = bpy.context.view_layer
    before = set(bpy.data.objects)
    bpy.ops.object.armature_human_metarig_add()
    new = [o for o in bpy.data.objects if o not in before and o.type == 'ARMATURE']
    if not new:
        raise RuntimeError("Rigify did not add a metarig")
    obj = new[0]
    obj.name = obj.data.name = name
    obj.location = location
    view_layer.update()
    mapping = _rt.resolve_bone_map(obj, RIGS["rigify"])
    joints = np.array([tuple(obj.data.bones[mapping[j]].head_local) for j in _rt.JOINT_NAMES])
    for jn in _rt.JOINT_NAMES:
        obj.data.bones[mapping[jn]].use_deform = True
    mesh = bpy.data.meshes.new(f"{name}_body")
    # the mannequin's body builder, on the metarig's own rest joints (groups = joint indices)
    _mq._build_body(mesh, joints)
    body = bpy.data.objects.new(f"{name}_body", mesh)
    for jn in _rt.JOINT_NAMES:
        body.vertex_groups.new(name=mapping[jn])
    body.parent = obj
    body.modifiers.new("Armature", 'ARMATURE').object = obj
    mesh.materials.append(_mq._material(f"{name}_material", color))
    body.color = color
    for coll in obj.users_collection:
        coll.objects.link(body)
    obj["intercmdm_bone_map"] = RIGS["rigify"]
    return obj


def add_person(rig: str, index: int, collection=None):
    """Add person ``index`` (1 or 2) as ``Person<index>``: ``rig`` is ``"mannequin"`` or ``"rigify"``.
    Returns ``(armature object, bone-map preset name)``."""
    if rig not in RIGS:
        raise ValueError(f"rig: unknown rig {rig!r}; choose {' or '.join(RIGS)}")
    color = _mq.PERSON_COLORS[index - 1]
    location = (_REST_X[index - 1], 0.0, 0.0)
    if rig == "mannequin":
        obj = _mq.create_mannequin(f"Person{index}", collection, color, location=location)
    else:
        obj = _rigify_person(f"Person{index}", color, location)
        if collection is not None:
            for o in [obj, *obj.children]:
                for c in list(o.users_collection):
                    c.objects.unlink(o)
                collection.objects.link(o)
    return obj, RIGS[rig]


def bodies_of(armature):
    return [c for c in armature.children if c.type == 'MESH']


# ----------------------------------------------------------------------------- scene pieces

def add_caption_markers(scene, boundaries, captions, start_frame: int = 1) -> list:
    """One marker per segment at ``start_frame + boundaries[i]``, named after caption ``i``
    (Blender keeps 63 characters). Returns ``[(frame, name)]``."""
    out = []
    for i, b in enumerate(list(boundaries)[:-1]):
        name = (captions[i] if i < len(captions) and captions[i] else f"segment {i + 1}")[:63]
        frame = int(start_frame + b)
        scene.timeline_markers.new(name, frame=frame)
        out.append((frame, name))
    return out


def body_bounds(scene, people, frames) -> np.ndarray:
    """World-space corners of the deformed body meshes of ``people`` at ``frames``: ``[N, 3]``.
    (People without a body contribute their bone heads.) The current frame is restored."""
    old = scene.frame_current
    pts = []
    try:
        for f in frames:
            scene.frame_set(int(f))
            dg = bpy.context.evaluated_depsgraph_get()
            for arm in people:
                meshes = bodies_of(arm)
                if not meshes:
                    ob = arm.evaluated_get(dg)
                    M = np.array(ob.matrix_world)
                    h = np.array([tuple(pb.head) for pb in ob.pose.bones])
                    pts.append(h @ M[:3, :3].T + M[:3, 3])
                for m in meshes:
                    ob = m.evaluated_get(dg)
                    M = np.array(ob.matrix_world)
                    bb = np.array([tuple(c) for c in ob.bound_box])
                    pts.append(bb @ M[:3, :3].T + M[:3, 3])
    finally:
        scene.frame_set(old)
    return np.concatenate(pts, 0) if pts else np.zeros((0, 3))


def add_ground(scene, center_xy=(0.0, 0.0), size: float = 40.0, collection=None, z: float = 0.0):
    """A square ground plane of side ``size`` at height ``z`` centred on ``center_xy``."""
    h = 0.5 * float(size)
    cx, cy, z = (float(c) for c in (*center_xy, z))
    mesh = bpy.data.meshes.new("Ground")
    mesh.from_pydata([(cx - h, cy - h, z), (cx + h, cy - h, z), (cx + h, cy + h, z),
                      (cx - h, cy + h, z)], [], [(0, 1, 2, 3)])
    mesh.update()
    obj = bpy.data.objects.new("Ground", mesh)
    mesh.materials.append(_mq._material("Ground_material", GROUND_COLOR))
    obj.color = GROUND_COLOR
    (collection or scene.collection).objects.link(obj)
    return obj


def add_sun(scene, direction=(0.35, -0.45, -0.82), energy: float = 3.0, collection=None):
    """A sun light shining along ``direction`` (world); Workbench's shadow follows it too."""
    import mathutils
    light = bpy.data.lights.new("Sun", 'SUN')
    light.energy = float(energy)
    obj = bpy.data.objects.new("Sun", light)
    d = mathutils.Vector(direction).normalized()
    obj.rotation_euler = d.to_track_quat('-Z', 'Y').to_euler()
    obj.location = (0.0, 0.0, 6.0)
    (collection or scene.collection).objects.link(obj)
    # Workbench: light_direction points towards the light
    scene.display.light_direction = tuple(-d)
    return obj


def _look_basis(azimuth_deg: float, elevation_deg: float):
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    to_cam = np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
    fwd = -to_cam
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return fwd, right, up


def _camera_setup(scene, camera, lens, width, height):
    if camera is None:
        cam = bpy.data.cameras.new("Camera")
        camera = bpy.data.objects.new("Camera", cam)
        scene.collection.objects.link(camera)
    cam = camera.data
    cam.lens = float(lens)
    cam.sensor_fit = 'HORIZONTAL'
    cam.sensor_width = 36.0
    cam.shift_x = cam.shift_y = 0.0
    tan_h = 0.5 * cam.sensor_width / cam.lens
    return camera, tan_h, tan_h * height / width


def _fit_distance(points, centre, basis, tan_h, tan_v, margin) -> float:
    """The smallest distance along the view direction from ``centre`` at which every point of
    ``points [N, 3]`` lies within ``margin`` of the frame's half-width and half-height around the
    frame's centre."""
    fwd, right, up = basis
    rel = np.asarray(points, dtype=np.float64).reshape(-1, 3) - centre
    x, y, z = rel @ right, rel @ up, rel @ fwd
    ext = float(np.max(np.linalg.norm(rel, axis=1))) + 0.1
    lo, hi = 0.0, 4.0 * ext / min(tan_h, tan_v) + ext
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        depth = mid + z
        ok = np.all(depth > 0.05) and np.all(np.abs(x) <= margin * tan_h * depth) and \
            np.all(np.abs(y) <= margin * tan_v * depth)
        hi, lo = (mid, lo) if ok else (hi, mid)
    return hi


def _place(camera, centre, d, basis, ext):
    import mathutils
    fwd, right, up = basis
    m = np.stack([right, up, -fwd], 1)              # camera x, y, z (looks along -z)
    camera.matrix_world = mathutils.Matrix.Translation((centre - d * fwd).tolist()) @ \
        mathutils.Matrix(m.tolist()).to_4x4()
    camera.data.clip_start = max(0.05, 0.1 * (d - ext))
    camera.data.clip_end = d + 20.0 * ext + 100.0


def frame_camera(scene, points, *, width: int, height: int, lens: float = 35.0,
                 azimuth_deg: float = 20.0, elevation_deg: float = 14.0, margin: float = 0.9,
                 camera=None):
    """Place (or add) a still scene camera so that every world point of ``points [N, 3]`` is in view.

    The view direction is fixed (from the front, people face -Y, turned ``azimuth_deg`` and looking
    down ``elevation_deg``), aimed at the points' centre; the distance is the smallest at which they
    fill at most ``margin`` of the frame in both directions (``width``/``height``: the render
    aspect). Returns the camera object. :func:`track_camera` follows moving people instead."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(P):
        P = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.8]])
    camera, tan_h, tan_v = _camera_setup(scene, camera, lens, width, height)
    basis = _look_basis(azimuth_deg, elevation_deg)
    c = 0.5 * (P.min(0) + P.max(0))
    d = _fit_distance(P, c, basis, tan_h, tan_v, margin)
    _place(camera, c, d, basis, float(np.max(np.linalg.norm(P - c, axis=1))) + 0.1)
    scene.camera = camera
    return camera


def track_camera(scene, frames, points_per_frame, *, width: int, height: int, lens: float = 35.0,
                 azimuth_deg: float = 20.0, elevation_deg: float = 14.0, margin: float = 0.85,
                 smooth_s: float = 1.0, camera=None):
    """An animated scene camera that keeps the points of every frame in view: on each of ``frames``
    it aims at the centre of that frame's points (``points_per_frame``: one ``[N, 3]`` array per
    frame, e.g. both people's bodies) from the fixed view direction of :func:`frame_camera`, at the
    distance their spread needs. The centre is smoothed over ``smooth_s`` seconds and the distance
    is the largest any frame within that window needs, then smoothed, so the camera glides instead
    of jittering and never cuts a body off. Keys the camera's location (linear). Returns it."""
    frames = [int(f) for f in frames]
    if not frames:
        raise ValueError("track_camera needs at least one frame")
    camera, tan_h, tan_v = _camera_setup(scene, camera, lens, width, height)
    basis = _look_basis(azimuth_deg, elevation_deg)
    C, D, ext = [], [], 0.1
    for P in points_per_frame:
        P = np.asarray(P, dtype=np.float64).reshape(-1, 3)
        c = 0.5 * (P.min(0) + P.max(0))
        C.append(c)
        D.append(_fit_distance(P, c, basis, tan_h, tan_v, margin))
        ext = max(ext, float(np.max(np.linalg.norm(P - c, axis=1))) + 0.1)
    C, D = np.array(C), np.array(D)
    step = max(1, int(np.median(np.diff(frames)))) if len(frames) > 1 else 1
    fps = scene.render.fps / (scene.render.fps_base or 1.0)
    w = max(0, int(round(0.5 * smooth_s * fps / step)))
    idx = np.arange(len(frames))
    win = [slice(max(0, i - w), i + w + 1) for i in idx]
    Dm = np.array([D[s].max() for s in win])
    Cs = np.array([C[s].mean(0) for s in win])
    Ds = np.array([Dm[s].mean() for s in win])
    # smoothing may pull a frame's centre away from its points: never closer than that frame needs
    for i, P in enumerate(points_per_frame):
        Ds[i] = max(Ds[i], _fit_distance(P, Cs[i], basis, tan_h, tan_v, margin))
    if camera.animation_data is not None:
        camera.animation_data_clear()
    for f, c, d in zip(frames, Cs, Ds):
        _place(camera, c, d, basis, ext)
        camera.keyframe_insert("location", frame=f)
    camera.data.clip_end = float(Ds.max()) + 20.0 * ext + 100.0
    scene.camera = camera
    return camera


def build_demo_scene(joints2, boundaries, captions, *, rig: str = "mannequin", take: str = "demo",
                     start_frame: int = 1, width: int = 640, height: int = 360, on_step=None) -> DemoScene:
    """Add two people, bake ``joints2 [2, T, 22, 3]`` (our frame, metres, 30 fps) onto them, and add
    the ground, sun, camera (aspect ``width:height``), frame range and caption markers to the
    current scene (start from :func:`new_scene`). ``on_step(name)`` is called after each step
    (``people``, ``retarget``, ``markers``, ``camera``, ``ground``). Returns a :class:`DemoScene`."""
    step = on_step or (lambda _name: None)
    joints2 = np.asarray(joints2, dtype=np.float64)
    if joints2.ndim != 4 or joints2.shape[0] != 2 or joints2.shape[2:] != (22, 3) or joints2.shape[1] < 1:
        raise ValueError(f"joints2 must be [2, T, 22, 3] with T >= 1, got {list(joints2.shape)}")
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = FPS, 1.0
    people, maps = zip(*(add_person(rig, p) for p in (1, 2)))
    step("people")
    # at the origin: the retargeter compensates any object transform, and Blender's BVH exporter
    # writes armature space, which is then the world
    for arm in people:
        arm.location = (0.0, 0.0, 0.0)
    bpy.context.view_layer.update()
    actions = _rt.retarget_pair(joints2, people, maps, take=take, start_frame=start_frame)
    T = joints2.shape[1]
    scene.frame_start, scene.frame_end = int(start_frame), int(start_frame + T - 1)
    scene.frame_current = scene.frame_start
    step("retarget")
    markers = add_caption_markers(scene, boundaries, captions, start_frame)
    step("markers")
    frames = sorted(set(list(range(scene.frame_start, scene.frame_end + 1, 3)) + [scene.frame_end]))
    per_frame = [body_bounds(scene, people, [f]) for f in frames]
    pts = np.concatenate(per_frame, 0)
    camera = track_camera(scene, frames, per_frame, width=width, height=height)
    step("camera")
    lo, hi = pts.min(0), pts.max(0)
    # the floor is z = 0; a motion whose feet sink below it (an untrained model) lowers the ground
    # so that it never hides a body
    add_ground(scene, 0.5 * (lo[:2] + hi[:2]), size=max(200.0, 6.0 * float(np.max(hi[:2] - lo[:2]))),
               z=min(0.0, float(lo[2])))
    add_sun(scene)
    world = bpy.data.worlds.new("World")
    world.color = WORLD_COLOR
    scene.world = world
    step("ground")
    return DemoScene(scene=scene, people=tuple(people), bone_maps=tuple(maps), actions=tuple(actions),
                     camera=camera, frame_start=scene.frame_start, frame_end=scene.frame_end,
                     markers=markers)


# ----------------------------------------------------------------------------- rendering

def setup_workbench(scene, width: int, height: int, *, samples: str = "8") -> None:
    """Workbench at ``width x height``: studio light, material colours, soft shadows, the Standard
    view transform (colours as given), anti-aliasing ``samples`` (``"OFF"``, ``"FXAA"``, ``"5"``,
    ``"8"``, ...)."""
    r = scene.render
    r.engine = 'BLENDER_WORKBENCH'
    r.resolution_x, r.resolution_y = int(width), int(height)
    r.resolution_percentage = 100
    r.film_transparent = False
    r.use_file_extension = True
    sh = scene.display.shading
    sh.light = 'STUDIO'
    sh.color_type = 'MATERIAL'
    sh.show_shadows = True
    sh.shadow_intensity = 0.45
    sh.show_cavity = False
    sh.background_type = 'WORLD'
    scene.display.render_aa = samples
    scene.view_settings.view_transform = 'Standard'
    scene.view_settings.look = 'None'
    if scene.world is None:
        scene.world = bpy.data.worlds.new("World")
        scene.world.color = WORLD_COLOR


def has_ffmpeg() -> bool:
    """Whether this Blender can write video (its FFMPEG output)."""
    try:
        return bool(bpy.app.build_options.codec_ffmpeg) and bool(bpy.app.ffmpeg.supported)
    except AttributeError:  # pragma: no cover - very old builds
        return False


def _image_output(scene, fmt: str) -> None:
    s = scene.render.image_settings
    if hasattr(s, "media_type"):  # Blender 5.0: image vs video outputs
        s.media_type = 'VIDEO' if fmt == 'FFMPEG' else 'IMAGE'
    s.file_format = fmt
    if fmt == 'PNG':
        s.color_mode = 'RGB'
        s.color_depth = '8'
        s.compression = 90


def render_stills(scene, frames, folder, *, prefix: str = "frame_", antialiasing: str | None = None,
                  on_frame=None) -> list:
    """Render each frame of ``frames`` to ``folder/<prefix>NNNN.png``; returns the paths.
    ``antialiasing``: Workbench's ``render_aa`` for these (``None``: the scene's).
    ``on_frame(path)`` after each."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    _image_output(scene, 'PNG')
    old, old_aa = scene.frame_current, scene.display.render_aa
    if antialiasing is not None:
        scene.display.render_aa = antialiasing
    paths = []
    try:
        for f in frames:
            scene.frame_set(int(f))
            path = folder / f"{prefix}{int(f):04d}.png"
            scene.render.filepath = str(path)
            bpy.ops.render.render(write_still=True)
            paths.append(path)
            if on_frame is not None:
                on_frame(path)
    finally:
        scene.frame_set(old)
        scene.display.render_aa = old_aa
    return paths


def render_video(scene, path, *, frame_start=None, frame_end=None, frame_step: int = 1,
                 antialiasing: str | None = "FXAA", on_frame=None) -> Path:
    """Render the scene's frame range (or ``frame_start..frame_end``) to an H.264 MP4 at ``path``
    through Blender's FFMPEG output. ``frame_step`` > 1 renders every n-th frame at ``fps / n``.
    ``antialiasing``: Workbench's ``render_aa`` for the video (FXAA: several times faster than the
    multi-sample settings; ``None`` keeps the scene's). ``on_frame()`` after each frame.
    Raises ``RuntimeError`` without FFMPEG."""
    if not has_ffmpeg():
        raise RuntimeError("this Blender build has no FFMPEG video output")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    r = scene.render
    old = (r.filepath, scene.frame_start, scene.frame_end, scene.frame_step, r.fps, r.fps_base,
           r.use_file_extension, scene.display.render_aa)
    if antialiasing is not None:
        scene.display.render_aa = antialiasing
    _image_output(scene, 'FFMPEG')
    ff = r.ffmpeg
    ff.format = 'MPEG4'
    ff.codec = 'H264'
    ff.constant_rate_factor = 'MEDIUM'
    ff.ffmpeg_preset = 'GOOD'
    ff.audio_codec = 'NONE'
    if frame_start is not None:
        scene.frame_start = int(frame_start)
    if frame_end is not None:
        scene.frame_end = int(frame_end)
    step = max(1, int(frame_step))
    scene.frame_step = step
    r.fps_base = float(step)          # every n-th frame shown at fps / n: real time
    r.use_file_extension = False
    r.filepath = str(path)

    def _post(*_args):
        if on_frame is not None:
            on_frame()
    bpy.app.handlers.render_post.append(_post)
    try:
        bpy.ops.render.render(animation=True)
    finally:
        bpy.app.handlers.render_post.remove(_post)
        (r.filepath, scene.frame_start, scene.frame_end, scene.frame_step, r.fps, r.fps_base,
         r.use_file_extension, scene.display.render_aa) = old
        _image_output(scene, 'PNG')
    if not path.is_file():
        raise RuntimeError(f"Blender wrote no video at {path}")
    return path


def sheet_frames(frame_start: int, frame_end: int, n: int) -> list:
    """``n`` frames spread evenly over ``frame_start..frame_end`` (both ends included)."""
    n = max(1, int(n))
    if n == 1:
        return [int(round(0.5 * (frame_start + frame_end)))]
    return sorted(set(int(round(v)) for v in np.linspace(frame_start, frame_end, n)))


def load_rgba(path) -> np.ndarray:
    """An image file as float32 ``[H, W, 4]`` in [0, 1], top row first (through bpy.data.images)."""
    img = bpy.data.images.load(str(path), check_existing=False)
    try:
        w, h = img.size
        px = np.empty(w * h * 4, dtype=np.float32)
        img.pixels.foreach_get(px)
        return px.reshape(h, w, 4)[::-1].copy()
    finally:
        bpy.data.images.remove(img)


def save_rgba(array, path) -> Path:
    """Save float ``[H, W, 3|4]`` in [0, 1] (top row first) as an 8-bit RGB PNG (through
    bpy.data.images; alpha is dropped). The values are display values (written as they are, no
    colour transform)."""
    a = np.asarray(array, dtype=np.float32)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"expected an image [H, W, 3|4], got {list(a.shape)}")
    if a.shape[2] == 3:
        a = np.concatenate([a, np.ones(a.shape[:2] + (1,), np.float32)], 2)
    h, w = a.shape[:2]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = bpy.data.images.new("intercmdm_save", w, h, alpha=True)
    scene = bpy.context.scene
    st = scene.render.image_settings
    keep = [(k, getattr(st, k)) for k in ("media_type", "file_format", "color_mode", "color_depth",
                                          "compression") if hasattr(st, k)]
    try:
        img.colorspace_settings.name = 'Non-Color'   # bytes written as given, no view transform
        img.pixels.foreach_set(np.clip(a[::-1], 0.0, 1.0).ravel())
        _image_output(scene, 'PNG')                  # 8-bit RGB: half the size of RGBA
        img.save_render(str(path), scene=scene)
    finally:
        bpy.data.images.remove(img)
        for k, v in keep:
            setattr(st, k, v)
    return path
