"""The generation job behind Generate / Extend, its operators (generate, extend, cancel) and the warm worker.

Logic lives here and in the plain modules (`timeline_io`, `deps`, `worker_client`, `retarget`);
`addon/__init__.py` only draws and registers. No torch anywhere: the model runs in the worker process
(`intercmdm_core/worker.py`, protocol in docs/WORKER.md).

A job (`GenerationJob`) checks every input first (people, bone maps, timeline, checkpoint, Python) and
reports the first problem as one sentence; nothing in the scene changes before those checks pass. It
then starts the worker, keys each 12-frame block as it arrives (`retarget.RetargetSession`), and on
`done` adds the caption markers and stores the rollout state and the joints of the take in two Text
datablocks, so Extend continues the take after the file is reopened. On failure or cancel it restores
the scene (previous actions and slots, no new actions, no markers, the old frame range) unless
`scene.intercmdm.keep_partial` asks to keep the blocks already shown.

Extend re-bakes the whole take into a new action per person (the stored joints first, with the stored
scale and anchor, then the new blocks), so the seam is continuous and the previous take action is only
replaced once the extension succeeded.
"""
from __future__ import annotations
from __future__ import annotations

import base64
import os
import random
import shutil
import tempfile
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import bpy
from bpy.props import BoolProperty
from bpy.types import Operator

from . import deps, timeline_io
from .common import (TINY_CHECKPOINT, STATE_PREFIX, JOINTS_PREFIX, UserError, add_timeline_markers,
                     assign_action, checkpoint_for_worker, decode_array, encode_array, np_module, props_of,
                     redraw_ui, remove_timeline_markers, resolve_mapping, retarget_module, runtime, slot_of,
                     text_content, unique_take_name, write_text)
from .worker_client import WorkerClient, WorkerError

CANCEL_GRACE_S = 3.0
LIVE_BAKE_INTERVAL_S = 0.5     # live preview keys the blocks received at most this often
MAX_OBSERVED_FRAMES = 30 * 600


# -- the job ------------------------------------------------------------------------------------------
@dataclass
class Target:
    person: int                 # 1 or 2
    obj_name: str
    mapping: dict
    map_name: str
    prev_action_name: str = ""
    prev_slot_id: str = ""
    prev_fake_user: bool = False
    session: object = None      # RetargetSession
    old_take_action: str = ""   # extend: the take action this one replaces


@dataclass
class Plan:
    kind: str                   # generate | extend
    scene_name: str
    take: str
    start_frame: int            # scene frame of the take's frame 0
    motion_offset: int          # extend: take frames already there
    segments: list
    request: dict
    interpreter: object
    worker_args: list
    targets: list
    observed_person: int = 0
    observed_joints: object = None
    anchor: object = None
    scales: dict = field(default_factory=dict)
    old_joints: object = None
    segments_done: int = 0
    checkpoint: str | None = None
    seed: int = 0
    fps: float = 30.0            # the scene's frame rate: the take is resampled to it
    notes: list = field(default_factory=list)     # what the user should know (shown with the take)


def plan_job(context, kind: str) -> Plan:
    """Check everything and build the worker request. Raises UserError; changes nothing."""
    scene = context.scene
    props = scene.intercmdm
    prefs = deps.preferences(context)
    take = props.take

    if kind == "extend":
        if not take.valid or take.state_text is None:
            raise UserError("Nothing to extend: generate a take first (Extend continues the last complete "
                            "take of this scene)")
        new_items = list(props.segments)[take.segments_done:]
        if not new_items:
            raise UserError(f"Add segments after the {take.segments_done} already generated, then press "
                            f"Extend")
        segs = [timeline_io.item_to_dict(s) for s in new_items]
        problems = [p.replace(f"Segment {i + 1}:", f"Segment {take.segments_done + i + 1}:")
                    for i, s in enumerate(segs) if (p := timeline_io.check_segment(i, s))]
    else:
        segs = [timeline_io.item_to_dict(s) for s in props.segments]
        problems = timeline_io.check_segments(segs)
    if problems:
        raise UserError(problems[0])

    observed_person = 0
    observed_joints = None
    observed_read = None
    notes: list[str] = []
    targets: list[Target] = []
    if kind == "extend":
        observed_person = take.observed_person
        if observed_person:
            notes.extend(reaction_mask_notes(segs, 3 - observed_person, first=take.segments_done + 1))
        for p in (1, 2):
            if observed_person == p:
                continue
            obj = getattr(take, f"person{p}")
            if obj is None:
                raise UserError(f"Person {p}'s armature of take {take.name!r} was deleted; generate a new take")
            action = getattr(take, f"action{p}")
            if action is None:
                raise UserError(f"The action of person {p} of take {take.name!r} was deleted; generate a new take")
            mapping = resolve_mapping(obj, getattr(take, f"map{p}"), f"Person {p}")
            targets.append(Target(p, obj.name, mapping, getattr(take, f"map{p}"), old_take_action=action.name))
    elif props.observed is not None:
        observed_person = int(props.observed_person)
        q = 3 - observed_person
        obs = props.observed
        tgt = getattr(props, f"person{q}")
        if tgt is None:
            raise UserError(f"Reaction mode: choose the armature of Person {q} (the one to generate)")
        if tgt == obs:
            raise UserError(f"Reaction mode: the observed armature {obs.name!r} cannot also be Person {q}, "
                            f"the person to generate")
        obs_map = resolve_mapping(obs, props.observed_map, "The observed armature")
        ad = obs.animation_data
        if ad is None or ad.action is None:
            raise UserError(f"Reaction mode: the observed armature {obs.name!r} has no animation; give it an "
                            f"action (e.g. import a BVH) or clear the Observed field")
        mapping = resolve_mapping(tgt, getattr(props, f"person{q}_map"), f"Person {q}")
        targets.append(Target(q, tgt.name, mapping, getattr(props, f"person{q}_map")))
        notes.extend(reaction_mask_notes(segs, q))
        # All of the observed action from the start frame on (at least the timeline), so that Extend can
        # continue the reaction as far as the observed motion goes; read at the motion's 30 fps.
        fps = retarget_module().scene_fps(scene)
        frames = timeline_io.total_frames(segs)
        action_end = float(ad.action.frame_range[1])
        observed_frames = int((action_end - props.start_frame) * timeline_io.FPS / fps + 1e-6) + 1
        if observed_frames < 1:
            raise UserError(f"Reaction mode: the observed armature {obs.name!r} is animated only before the "
                            f"start frame {props.start_frame}; lower the start frame (Settings)")
        if observed_frames < frames:
            notes.append(f"The observed motion ends after {observed_frames / timeline_io.FPS:.2f} s (scene frame "
                         f"{int(action_end)}), the timeline lasts {frames / timeline_io.FPS:.2f} s: for the last "
                         f"{(frames - observed_frames) / timeline_io.FPS:.2f} s the observed person holds its last "
                         f"pose and Person {q} reacts to that")
        frames = min(max(frames, observed_frames), MAX_OBSERVED_FRAMES)
        observed_read = (obs, obs_map, [props.start_frame + k * fps / timeline_io.FPS for k in range(frames)])
    else:
        p1, p2 = props.person1, props.person2
        if p1 is None or p2 is None:
            missing = " and ".join(f"Person {i}" for i, o in ((1, p1), (2, p2)) if o is None)
            raise UserError(f"Choose an armature for {missing} in the People panel (or press Add mannequins)")
        if p1 == p2:
            raise UserError(f"Person 1 and Person 2 are the same armature {p1.name!r}; choose two different "
                            f"armatures")
        for p, obj in ((1, p1), (2, p2)):
            mapping = resolve_mapping(obj, getattr(props, f"person{p}_map"), f"Person {p}")
            targets.append(Target(p, obj.name, mapping, getattr(props, f"person{p}_map")))

    for t in targets:
        obj = bpy.data.objects[t.obj_name]
        ad = obj.animation_data
        if ad is not None and getattr(ad, "use_tweak_mode", False):
            raise UserError(f"{obj.name!r} is in NLA tweak mode; leave tweak mode first")

    if kind == "extend":
        checkpoint = take.checkpoint or None
        if checkpoint not in (None, TINY_CHECKPOINT) and not Path(checkpoint).exists():
            raise UserError(f"The checkpoint of take {take.name!r} is gone ({checkpoint}); Extend needs the "
                            f"checkpoint the take was made with")
        if checkpoint is None:
            checkpoint_for_worker("")
    else:
        checkpoint = checkpoint_for_worker(props.checkpoint)

    res = deps.resolve(prefs)
    if not res.ok:
        raise UserError(res.message)

    if observed_read is not None:          # last: it steps through the frames of the observed action
        try:
            observed_joints = retarget_module().armature_world_joints(*observed_read)
        except ValueError as exc:
            raise UserError(f"Reaction mode: cannot read the observed armature: {exc}") from None
        observed_joints = observed_joints * float(props.observed_scale)
        check_observed_scale(observed_joints, observed_read[0].name, float(props.observed_scale))

    seed = int(take.seed) if kind == "extend" else (random.randrange(0, 2**31 - 1) if props.random_seed
                                                      else int(props.seed))
    request = {"cmd": kind, "timeline": {"segments": [timeline_io.segment_to_dict(s) for s in segs]},
               "checkpoint": checkpoint, "steps": int(props.steps), "cfg_scale": float(props.cfg_scale),
               "seed": seed, "device": getattr(prefs, "device", "auto") if prefs else "auto",
               "cleanup": bool(getattr(props, "cleanup", True)),
               "start_candidates": int(getattr(props, "start_candidates", 8))}
    worker_args = []
    if prefs is not None and prefs.threads > 0:
        worker_args += ["--threads", str(prefs.threads)]

    plan = Plan(kind=kind, scene_name=scene.name, take="", start_frame=int(props.start_frame),
                motion_offset=0, segments=segs, request=request, interpreter=res.interpreter,
                worker_args=worker_args, targets=targets, observed_person=observed_person,
                observed_joints=observed_joints, checkpoint=checkpoint, seed=seed,
                fps=retarget_module().scene_fps(scene), notes=notes)
    if kind == "extend":
        try:
            state_b64 = "".join(text_content(take.state_text).split())
            plan.old_joints = decode_array(text_content(take.joints))
        except (ValueError, zlib.error, TypeError) as exc:
            raise UserError(f"The saved data of take {take.name!r} is damaged ({exc}); generate a new take") from None
        if not state_b64 or plan.old_joints.shape[1] != take.frames:
            raise UserError(f"The saved data of take {take.name!r} is incomplete; generate a new take")
        request["state"] = state_b64
        plan.take = take.name
        plan.start_frame = take.start_frame
        plan.motion_offset = take.frames
        plan.anchor = tuple(take.anchor)
        plan.scales = {1: take.scale1, 2: take.scale2}
        plan.segments_done = take.segments_done
        if abs(take.fps - plan.fps) > 1e-6:
            raise UserError(f"The scene's frame rate is {plan.fps:g} fps but take {take.name!r} was made at "
                            f"{take.fps:g} fps; set Output > Frame Rate back to {take.fps:g} fps to extend it, or "
                            f"generate a new take")
        if take.observed_person:
            reach = -(-take.observed_frames // timeline_io.BLOCK_FRAMES) * timeline_io.BLOCK_FRAMES
            need = take.frames + timeline_io.total_frames(segs)
            if need > reach:
                left = max(reach - take.frames, 0)
                hint = (f"shorten the new segments to at most {left} frames ({left / timeline_io.FPS:.1f} s)"
                        if left >= timeline_io.BLOCK_FRAMES else "the observed motion ends with the take")
                raise UserError(f"Reaction mode: the observed motion covers {reach} frames, the extended take "
                                f"would need {need}; {hint}, or animate the observed armature further and "
                                f"generate the reaction again")
    else:
        plan.take = unique_take_name(props.take_name)
    request["id"] = plan.take
    if observed_person:
        request["observed_person"] = observed_person
    return plan


#: a leg (hip -> knee -> ankle, metres, median over the observed frames) outside this range is not a human's
PLAUSIBLE_LEG_M = (0.35, 1.5)


def check_observed_scale(joints, name: str, scale: float) -> None:
    """UserError when the observed armature is far larger or smaller than a human (a BVH imported at the
    wrong scale: Blender's importer at its default scale puts CMU hips 17.85 m up), with the scale factor
    that fixes it. Measured on the legs' length, which no pose changes."""
    np = np_module()
    J = {"lh": 1, "rh": 2, "lk": 4, "rk": 5, "la": 7, "ra": 8}
    seg = lambda a, b: np.linalg.norm(joints[:, J[a]] - joints[:, J[b]], axis=-1)     # noqa: E731
    leg = float(np.median(0.5 * (seg("lh", "lk") + seg("lk", "la") + seg("rh", "rk") + seg("rk", "ra"))))
    lo, hi = PLAUSIBLE_LEG_M
    if lo <= leg <= hi:
        return
    hips = float(np.median(joints[:, 0, 1]))
    fix = 0.85 / max(leg, 1e-6) * scale
    raise UserError(f"Reaction mode: the observed armature {name!r} is not human-sized: its legs are {leg:.2f} m long "
                    f"and its hips {hips:.2f} m up (a human's legs: {lo}-{hi} m; imported at the wrong scale?); set "
                    f"Reaction Mode > Scale to {fix:.4g}, or re-import it with Scale {fix:.4g} (Blender's BVH "
                    f"importer: Transform > Scale)")


def reaction_mask_notes(segs: list, reactor: int, first: int = 1) -> list:
    """Reaction mode runs every segment under the reactive mask (the observed motion is given whole, only the
    other person is generated). An Independent segment would mean the two ignore each other: refused
    (UserError). The other masks are run as Reactive, and said so. ``first``: the number of the first
    segment of ``segs`` in the timeline."""
    names = {"simultaneous": "Simultaneous", "leader_follower": "Leader-follower"}
    notes = []
    for i, sg in enumerate(segs, start=first - 1):
        if sg["mask"] == "independent":
            raise UserError(f"Segment {i + 1}: the Independent mask means the two people ignore each other, so "
                            f"nothing would react to the observed armature; choose Reactive for it, or clear "
                            f"Reaction Mode > Observed to generate both people")
        if sg["mask"] in names:
            notes.append(f"Segment {i + 1}: reaction mode runs {names[sg['mask']]} as Reactive (Person {reactor} "
                         f"reacts to the whole observed motion)")
        elif sg["mask"] == "reactive" and int(sg.get("reactor", reactor)) != reactor:
            notes.append(f"Segment {i + 1}: its reactor is the observed person; reaction mode makes Person "
                         f"{reactor} the reactor")
    return notes


class GenerationJob:
    """One Generate/Extend run: the worker process, the live bake, and the rollback."""

    def __init__(self, plan: Plan, *, keep_partial: bool, live_preview: bool, set_frame_range: bool,
                 add_markers: bool, keep_worker: bool = True):
        self.plan = plan
        self.keep_worker = keep_worker
        self.worker_key: tuple = ()
        self.request_id = ""
        self.worker_healthy = False
        self.keep_partial = keep_partial
        self.live_preview = live_preview
        self.set_frame_range = set_frame_range
        self.add_markers = add_markers
        self.client: WorkerClient | None = None
        self.tmpdir: str | None = None
        self.blocks: list = []              # [2, n, 22, 3] arrays, in order
        self._pending: list = []            # live preview: blocks received but not keyed yet
        self._last_bake = None
        self.frames_received = 0
        self.planned_frames = timeline_io.total_frames(plan.segments)
        self.progress = 0.0
        self.status = "starting the worker"
        self.cancelling = False
        self.cancel_time = 0.0
        self.finished = False
        self.outcome = ""                    # done | cancelled | failed
        self.message = ""
        self.changed = False
        self.markers_added: list = []
        self.final_warnings: list = []     # the take's notes and bake warnings, once done
        self.prev_range: tuple | None = None
        self.started = time.monotonic()

    # -- start ------------------------------------------------------------------------------------
    @property
    def scene(self):
        return bpy.data.scenes.get(self.plan.scene_name)

    def start(self) -> None:
        plan = self.plan
        req = dict(plan.request)
        self.tmpdir = tempfile.mkdtemp(prefix="intercmdm_")
        if plan.observed_joints is not None:
            path = os.path.join(self.tmpdir, "observed.npy")
            np_module().save(path, np_module().asarray(plan.observed_joints, dtype=np_module().float32))
            req["observed_path"] = path
        for t in plan.targets:
            obj = bpy.data.objects[t.obj_name]
            ad = obj.animation_data
            prev = ad.action if ad else None
            t.prev_action_name = prev.name if prev else ""
            slot = slot_of(ad)
            t.prev_slot_id = getattr(slot, "identifier", "") if slot is not None and prev is not None else ""
            t.prev_fake_user = bool(prev.use_fake_user) if prev else False
        interp = plan.interpreter
        self.worker_key = (interp.python, tuple(interp.extra_paths), tuple(plan.worker_args))
        self.request_id = req["id"] = f"{req['id']}#{int(time.time() * 1000) % 10**9}"
        self.client = take_warm_worker(self.worker_key)
        try:
            if self.client is None:
                self.client = WorkerClient(interp.python, extra_paths=interp.extra_paths, args=plan.worker_args)
                self.client.start()
            self.client.send(req)
        except WorkerError as exc:
            self._cleanup_worker()
            raise UserError(f"Cannot start the generation worker: {exc}. {deps.HOW_TO_FIX}") from None
        self.status = "loading the model"

    # -- polling ----------------------------------------------------------------------------------
    def step(self, timeout: float = 0.0) -> bool:
        """Handle the events that arrived; True once the job is finished."""
        if self.finished:
            return True
        events = self.client.poll()
        if not events and timeout > 0:
            ev = self.client.wait_event(timeout)
            events = [ev] if ev is not None else []
        for ev in events:
            try:
                self._handle(ev)
            except Exception as exc:  # noqa: BLE001 - a bug must not leave a half-made take
                self._fail(f"InterCMDM failed while applying the motion: {type(exc).__name__}: {exc}")
            if self.finished:
                return True
        if self.cancelling and not self.finished and time.monotonic() - self.cancel_time > CANCEL_GRACE_S:
            self._finish_cancelled()
        return self.finished

    def run_to_completion(self, poll_s: float = 0.05) -> None:
        while not self.step(timeout=poll_s):
            pass

    def _handle(self, ev: dict) -> None:
        kind = ev.get("event")
        if kind in ("progress", "block", "done", "cancelled", "error") and ev.get("id") not in (None, self.request_id):
            return                            # a late event of an earlier request on a reused worker
        if kind == "progress":
            total = max(int(ev.get("total") or 1), 1)
            self.progress = min(1.0, int(ev.get("done") or 0) / total)
            self.status = f"denoising {int(self.progress * 100)}%"
        elif kind == "block":
            self._on_block(ev)
        elif kind == "done":
            self._on_done(ev)
        elif kind == "cancelled":
            self._finish_cancelled()
        elif kind == "error":
            self.worker_healthy = True        # the worker reported it and goes on serving
            self._fail(_error_text(ev))
        elif kind == "exit":
            if self.cancelling:
                self._finish_cancelled()
            else:
                rc = ev.get("returncode")
                tail = (ev.get("stderr") or "").strip().splitlines()[-3:]
                more = (" Last output: " + " | ".join(tail)) if tail else ""
                self._fail(f"The generation worker stopped unexpectedly (exit code {rc}) after "
                           f"{self.frames_received} frames; the scene was {{kept}}.{more}")

    # -- blocks -----------------------------------------------------------------------------------
    def _on_block(self, ev: dict) -> None:
        np = np_module()
        joints = np.asarray(ev["joints"], dtype=np.float64)
        expected = self.plan.motion_offset + self.frames_received
        if int(ev.get("start_frame", -1)) != expected:
            raise RuntimeError(f"block out of order: frame {ev.get('start_frame')} where {expected} was due")
        if joints.ndim != 4 or joints.shape[0] != 2 or joints.shape[2:] != (22, 3):
            raise RuntimeError(f"block of shape {list(joints.shape)}")
        self.blocks.append(joints)
        self.frames_received += joints.shape[1]
        if self.live_preview:
            # Key what arrived, at most every LIVE_BAKE_INTERVAL_S: a bake has a fixed cost per call, so
            # keying every 12-frame block made a 300-frame take ten times dearer than one bake.
            self._pending.append(joints)
            now = time.monotonic()
            if self._last_bake is None or now - self._last_bake >= LIVE_BAKE_INTERVAL_S:
                self._flush_live()
                self._last_bake = time.monotonic()
        done = self.frames_received / max(self.planned_frames, 1)
        self.progress = max(self.progress, min(done, 1.0))
        self.status = f"{self.frames_received} / {self.planned_frames} frames"

    def _ensure_sessions(self, first_block) -> None:
        plan = self.plan
        if any(t.session is not None for t in plan.targets):
            return
        rt = retarget_module()
        np = np_module()
        if plan.anchor is None:
            if plan.observed_joints is not None:
                root = np.asarray(plan.observed_joints)[0, 0]
                plan.anchor = (float(root[0]), 0.0, float(root[2]))
            else:
                plan.anchor = tuple(float(v) for v in rt.pair_anchor(first_block[0], first_block[1]))
        for t in plan.targets:
            obj = bpy.data.objects.get(t.obj_name)
            if obj is None:
                raise RuntimeError(f"the armature {t.obj_name!r} was deleted during the run")
            scale = plan.scales.get(t.person) or "auto"
            t.session = rt.RetargetSession(obj, t.map_name or None, f"{plan.take}_P{t.person}", plan.start_frame,
                                           root_scale=scale, anchor=plan.anchor, fps=plan.fps)
            self.changed = True
            if plan.old_joints is not None and plan.old_joints.shape[1]:
                t.session.append(plan.old_joints[t.person - 1])

    def _flush_live(self) -> None:
        if self._pending:
            joints = np_module().concatenate(self._pending, axis=1)
            self._pending = []
            self._bake(joints)

    def _bake(self, joints) -> None:
        self._ensure_sessions(joints)
        for t in self.plan.targets:
            t.session.append(joints[t.person - 1])

    # -- the end ----------------------------------------------------------------------------------
    def _on_done(self, ev: dict) -> None:
        np = np_module()
        plan = self.plan
        frames = int(ev.get("frames", -1))
        if frames != self.frames_received:
            raise RuntimeError(f"the worker reported {frames} frames but sent {self.frames_received}")
        if not self.blocks:
            raise RuntimeError("the worker sent no frames")
        if self.live_preview:
            self._flush_live()
        else:
            self._bake(np.concatenate(self.blocks, axis=1))
        scene = self.scene
        new = np.concatenate(self.blocks, axis=1).astype(np.float32)
        joints = new if plan.old_joints is None else np.concatenate([plan.old_joints, new], axis=1)
        total = joints.shape[1]

        if self.add_markers:
            bounds = [int(b) for b in ev.get("boundaries", [])]
            caps = list(ev.get("captions", []))
            items = [(plan.start_frame + self._scene_offset(b), caps[i] if i < len(caps) else f"segment {i + 1}")
                     for i, b in enumerate(bounds[:-1]) if b >= plan.motion_offset]
            self.markers_added = add_timeline_markers(scene, items)

        if self.set_frame_range:
            self.prev_range = (scene.frame_start, scene.frame_end)
            scene.frame_start = plan.start_frame
            scene.frame_end = plan.start_frame + retarget_module().frames_at_rate(total, timeline_io.FPS, plan.fps) - 1

        # Extend: the re-baked actions replace the previous take actions, and take their names.
        for t in plan.targets:
            if t.old_take_action:
                old = bpy.data.actions.get(t.old_take_action)
                if old is not None and old != t.session.action:
                    name = old.name
                    bpy.data.actions.remove(old)
                    t.session.action.name = name

        props = scene.intercmdm
        take = props.take
        old_texts = [take.state_text, take.joints] if plan.kind == "generate" else []
        state = ev.get("state") or ""
        if not state and ev.get("state_path"):
            state = base64.b64encode(Path(ev["state_path"]).read_bytes()).decode("ascii")
        state_text = write_text(STATE_PREFIX + plan.take, base64.encodebytes(base64.b64decode(state)).decode("ascii"))
        joints_text = write_text(JOINTS_PREFIX + plan.take, encode_array(joints))
        for txt in old_texts:
            if txt is not None and txt not in (state_text, joints_text):
                bpy.data.texts.remove(txt)

        take.name = plan.take
        take.valid = True
        take.state_text = state_text
        take.joints = joints_text
        take.start_frame = plan.start_frame
        take.frames = total
        take.segments_done = plan.segments_done + len(plan.segments)
        take.observed_person = plan.observed_person
        if plan.kind == "generate":
            take.observed_frames = len(plan.observed_joints) if plan.observed_joints is not None else 0
        take.checkpoint = plan.checkpoint or ""
        take.seed = plan.seed
        if plan.kind == "generate":
            take.start_variant = int(ev.get("start_variant", -1))
        take.fps = plan.fps
        take.warnings = "\n".join(self.warnings())
        take.anchor = plan.anchor
        for p in (1, 2):
            t = next((t for t in plan.targets if t.person == p), None)
            if plan.kind == "generate":
                setattr(take, f"person{p}", bpy.data.objects.get(t.obj_name) if t else None)
                setattr(take, f"map{p}", t.map_name if t else "")
                setattr(take, f"scale{p}", float(t.session.scale) if t and t.session.scale else 0.0)
            if t is not None:
                setattr(take, f"action{p}", t.session.action)
        if plan.kind == "generate":
            props.seed = plan.seed if props.random_seed else props.seed
        secs = time.monotonic() - self.started
        what = "Extended" if plan.kind == "extend" else "Generated"
        names = ", ".join(t.session.action.name for t in plan.targets)
        msg = f"{what} take {plan.take!r}: {len(new[0])} new frames ({total} in all) in {secs:.1f} s; actions {names}"
        self.final_warnings = self.warnings()
        if self.final_warnings:
            msg += f"; {len(self.final_warnings)} warning(s) (in the panel under the take)"
        self._finish("done", msg)

    def _scene_offset(self, motion_frame: int) -> int:
        """Scene frames from the take's start to motion frame ``motion_frame`` (30 fps)."""
        return retarget_module().frame_at_rate(motion_frame, timeline_io.FPS, self.plan.fps)

    def warnings(self) -> list:
        """What the user should know about this take: the plan's notes, then each bake's warnings."""
        out = list(self.plan.notes)
        for t in self.plan.targets:
            if t.session is not None:
                out.extend(f"Person {t.person}: {w}" for w in t.session.warnings)
        return out

    def cancel(self) -> bool:
        """Ask the worker to stop. False if already cancelling or finished (Cancel pressed twice)."""
        if self.finished or self.cancelling:
            return False
        self.cancelling = True
        self.cancel_time = time.monotonic()
        self.status = "cancelling"
        try:
            self.client.send({"cmd": "cancel"})
        except WorkerError:
            self._finish_cancelled()
        return True

    def abort(self, why: str) -> None:
        """Stop at once (file load, add-on disabled): the worker is terminated, the scene left as is."""
        if not self.finished:
            self._cleanup_worker()
            self.finished, self.outcome, self.message = True, "failed", why

    def _finish_cancelled(self) -> None:
        if self.keep_partial and self.frames_received:
            self._keep_partial_take()
            self._finish("cancelled", f"Cancelled: kept the {self.frames_received} frames already shown "
                         f"(Extend needs a complete take)")
        else:
            self._rollback()
            self._finish("cancelled", "Cancelled; the scene is as it was")

    def _fail(self, message: str) -> None:
        if self.finished:
            return
        if self.keep_partial and self.frames_received:
            try:
                self._keep_partial_take()
            except Exception:  # noqa: BLE001 - keeping failed too: fall back to restoring
                self._rollback()
                message = message.replace("{kept}", "restored")
            message = message.replace("{kept}", f"kept with the {self.frames_received} frames already shown")
        else:
            self._rollback()
            message = message.replace("{kept}", "restored")
        self._finish("failed", message.replace("{kept}", "restored"))

    def _keep_partial_take(self) -> None:
        plan = self.plan
        scene = self.scene
        if self.live_preview:
            self._flush_live()
        elif self.blocks:
            self._bake(np_module().concatenate(self.blocks, axis=1))
        if self.add_markers and scene is not None:
            bounds = timeline_io.boundaries(plan.segments, plan.motion_offset)
            items = [(plan.start_frame + self._scene_offset(b), timeline_io.segment_label(s))
                     for b, s in zip(bounds[:-1], plan.segments) if b < plan.motion_offset + self.frames_received]
            self.markers_added = add_timeline_markers(scene, items)
        # The rollout state of a partial run is not sent back, so it cannot be extended.
        if scene is not None and plan.kind == "generate":
            scene.intercmdm.take.valid = False
        elif scene is not None:
            # extend: the old take actions stay (restored), the partial re-bake is kept beside them
            for t in plan.targets:
                old = bpy.data.actions.get(t.old_take_action) if t.old_take_action else None
                if old is not None:
                    old.use_fake_user = True
            scene.intercmdm.take.valid = False
        self.changed = self.changed or bool(self.frames_received)

    def _rollback(self) -> None:
        scene = self.scene
        for t in self.plan.targets:
            sess = t.session
            obj = bpy.data.objects.get(t.obj_name)
            prev = bpy.data.actions.get(t.prev_action_name) if t.prev_action_name else None
            if obj is not None:
                slot = None
                if prev is not None and t.prev_slot_id and hasattr(prev, "slots"):
                    slot = prev.slots.get(t.prev_slot_id)
                ad = obj.animation_data
                if sess is not None or (ad is not None and ad.action != prev):
                    assign_action(obj, prev, slot)
            if prev is not None:
                prev.use_fake_user = t.prev_fake_user
            if sess is not None:
                try:
                    bpy.data.actions.remove(sess.action)
                except (ReferenceError, RuntimeError):
                    pass
                t.session = None
        if scene is not None:
            remove_timeline_markers(scene, self.markers_added)
            if self.prev_range:
                scene.frame_start, scene.frame_end = self.prev_range
        self.markers_added = []
        self.changed = False

    def _finish(self, outcome: str, message: str) -> None:
        self.finished = True
        self.outcome = outcome
        self.message = message
        self.progress = 1.0 if outcome == "done" else self.progress
        self._cleanup_worker(keep=self.keep_worker and (outcome == "done" or self.worker_healthy))

    def _cleanup_worker(self, keep: bool = False) -> None:
        if keep and self.client is not None and self.client.alive():
            park_worker(self.worker_key, self.client)
            self.client = None
        if self.client is not None:
            try:
                self.client.stop(timeout=2.0)
            except Exception:  # noqa: BLE001
                self.client.terminate()
        if self.tmpdir:
            shutil.rmtree(self.tmpdir, ignore_errors=True)
            self.tmpdir = None


def _error_text(ev: dict) -> str:
    code, msg = ev.get("code", "internal"), ev.get("message", "unknown error")
    prefix = {"bad_checkpoint": "Checkpoint problem: ", "bad_timeline": "", "no_torch": "",
              "bad_state": "Cannot continue the take: ", "out_of_memory": "", "busy": ""}.get(code, "")
    text = prefix + msg
    if code == "internal":
        text = f"The generator failed: {msg}"
    return text[0].upper() + text[1:] if text else text


# -- a warm worker kept between runs (its model stays loaded) -------------------------------------------
WARM_IDLE_S = 600.0
_WARM: dict = {"key": None, "client": None, "since": 0.0}


def take_warm_worker(key) -> WorkerClient | None:
    """The parked worker if it was started the same way and still runs; else None (and it is stopped)."""
    client, same = _WARM["client"], _WARM["key"] == key
    _WARM.update(key=None, client=None)
    if client is None:
        return None
    if same and client.alive():
        client.poll()                      # drop anything left over
        return client
    client.stop(timeout=2.0)
    return None


def park_worker(key, client: WorkerClient) -> None:
    release_worker()
    _WARM.update(key=key, client=client, since=time.monotonic())
    if not bpy.app.background and not bpy.app.timers.is_registered(_idle_check):
        bpy.app.timers.register(_idle_check, first_interval=60.0, persistent=True)


def release_worker() -> None:
    """Stop the parked worker, if any."""
    client = _WARM["client"]
    _WARM.update(key=None, client=None)
    if client is not None:
        client.stop(timeout=2.0)


def warm_worker_pid() -> int | None:
    c = _WARM["client"]
    return c.pid if c is not None and c.alive() else None


def _idle_check():
    if _WARM["client"] is None:
        return None
    if time.monotonic() - _WARM["since"] > WARM_IDLE_S or not _WARM["client"].alive():
        release_worker()
        return None
    return 60.0


# -- the running job (one at a time) -----------------------------------------------------------------
_JOB: GenerationJob | None = None


def current_job() -> GenerationJob | None:
    return _JOB


def step_job(timeout: float = 0.0) -> GenerationJob | None:
    """Advance the running job (scripts and tests drive a job started with wait=False this way)."""
    job = _JOB
    if job is None:
        return None
    job.step(timeout)
    _sync_runtime(job)
    if job.finished:
        _end_job(job)
    return job


def _sync_runtime(job: GenerationJob) -> None:
    try:
        rt = runtime()
    except AttributeError:
        return
    rt.running = not job.finished
    rt.cancelling = job.cancelling and not job.finished
    rt.progress = job.progress
    rt.status = job.status
    rt.kind = job.plan.kind
    if job.finished:
        rt.last_message = job.message
        rt.last_ok = job.outcome == "done"
        rt.status = ""


def _end_job(job: GenerationJob) -> None:
    global _JOB
    if _JOB is job:
        _JOB = None
    _sync_runtime(job)
    redraw_ui()


def abort_running_job(why: str) -> None:
    job = _JOB
    if job is not None:
        job.abort(why)
        _end_job(job)


def _report_outcome(op, job: GenerationJob) -> set:
    if job.outcome == "done":
        op.report({"WARNING"} if job.final_warnings else {"INFO"}, job.message)
        for w in job.final_warnings:
            op.report({"WARNING"}, w)
    elif job.outcome == "cancelled":
        op.report({"WARNING"}, job.message)
    else:
        op.report({"ERROR"}, job.message)
    return {"FINISHED"} if job.changed else {"CANCELLED"}


class _GenerateBase:
    bl_options = {"REGISTER", "UNDO"}
    kind = "generate"

    wait: BoolProperty(name="Wait", default=True, options={"SKIP_SAVE", "HIDDEN"},
                       description="Background mode: run to completion before returning (False: start the "
                       "job and drive it with addon.generation.step_job)")

    _timer = None

    @classmethod
    def poll(cls, context):
        return context.scene is not None

    def execute(self, context):
        global _JOB
        if _JOB is not None:
            self.report({"ERROR"}, "A generation is already running; wait for it or press Cancel")
            return {"CANCELLED"}
        props = props_of(context)
        try:
            plan = plan_job(context, self.kind)
            prefs = deps.preferences(context)
            job = GenerationJob(plan, keep_partial=props.keep_partial, live_preview=props.live_preview,
                                set_frame_range=props.set_frame_range, add_markers=props.add_markers,
                                keep_worker=bool(getattr(prefs, "keep_worker", True)))
            job.start()
        except UserError as exc:
            runtime(context).last_message = str(exc)
            runtime(context).last_ok = False
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        _JOB = job
        _sync_runtime(job)
        background = bpy.app.background or context.window is None
        if background:
            if not self.wait:
                return {"FINISHED"}
            try:
                job.run_to_completion()
            finally:
                _end_job(job)
            return _report_outcome(self, job)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        redraw_ui()
        return {"RUNNING_MODAL"}

    def invoke(self, context, event):
        return self.execute(context)

    def modal(self, context, event):
        job = _JOB
        if job is None:                      # aborted (file load)
            self._stop_timer(context)
            return {"CANCELLED"}
        if event.type == "TIMER":
            job.step()
            _sync_runtime(job)
            if job.finished:
                self._stop_timer(context)
                _end_job(job)
                return _report_outcome(self, job)     # FINISHED (an undo step) when the scene changed
            redraw_ui()
            return {"PASS_THROUGH"}
        if event.type == "Z" and (event.ctrl or event.oskey) and event.value == "PRESS":
            self.report({"WARNING"}, "Undo is disabled while InterCMDM generates; press Cancel first")
            return {"RUNNING_MODAL"}
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
            return {"RUNNING_MODAL"}
        return {"PASS_THROUGH"}

    def _stop_timer(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None


class INTERCMDM_OT_generate(_GenerateBase, Operator):
    """Generate the timeline onto Person 1 and Person 2 (or, in reaction mode, the other person)"""
    bl_idname = "intercmdm.generate"
    bl_label = "Generate"
    kind = "generate"


class INTERCMDM_OT_extend(_GenerateBase, Operator):
    """Continue the last take with the segments added after it, from its saved rollout state"""
    bl_idname = "intercmdm.extend"
    bl_label = "Extend"
    kind = "extend"


class INTERCMDM_OT_cancel(Operator):
    """Stop the running generation"""
    bl_idname = "intercmdm.cancel"
    bl_label = "Cancel"
    bl_options = {"REGISTER"}

    def execute(self, context):
        job = _JOB
        if job is None or job.finished:
            self.report({"INFO"}, "Nothing to cancel: no generation is running")
            return {"CANCELLED"}
        if not job.cancel():
            self.report({"WARNING"}, "Already cancelling; the worker is being stopped")
            return {"CANCELLED"}
        _sync_runtime(job)
        self.report({"INFO"}, "Cancelling the generation")
        return {"FINISHED"}


classes = (INTERCMDM_OT_generate, INTERCMDM_OT_extend, INTERCMDM_OT_cancel)
