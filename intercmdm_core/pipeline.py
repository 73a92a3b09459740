"""The pipeline: checkpoint -> caption timeline -> two people's motion.

    pipe = InterCMDMPipeline.from_checkpoint()          # the bundled demo checkpoint
    motion = pipe.generate(load_timeline("presets/timelines/greeting.json"), seed=0)
    motion.save_npz("motion.npz")

Model (`model/dit.py`, `model/vae.py`), sampler (`sampling/sampler.py`, `sampling/rollout.py`) and text
encoder (`model/text.py`) are separate pieces; this file only wires them. The CLI, the worker and the
Blender add-on all call `generate`, which streams every 12-frame block as soon as it is clean
(`on_block`; the clean-up pass holds the last 4 frames of each block back until the next block is
decoded).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .motion import features as feat
from .motion.bodies import joint_in_torso
from .checkpoint import (CheckpointError, load_checkpoint, load_module_state, model_id, prefixed,
                         save_checkpoint)
from .config import FPS, FRAMES_PER_LATENT, InterCMDMConfig, check_start_candidates
from .model.dit import DSCausalDiT
from .sampling.rollout import RolloutState, rollout, segment_captions
from .sampling.sampler import GenerationCancelled
from .model.text import TextEncoder, build_text_encoder
from .timeline import Timeline
from .model.vae import TemporalVAE, pad_to_multiple

__all__ = ["InterCMDMPipeline", "Motion", "GenerationCancelled", "CheckpointError"]


@dataclass
class Motion:
    """Generated motion. joints [2, T, 22, 3] metres y-up 30 fps (only the frames this call made,
    starting at absolute frame `start_frame`); rotations [2, T, 22, 3, 3] local joint rotations;
    boundaries: absolute start frame of every segment of the take, then its end. captions: one line
    per segment (its shared caption, or "person 1's | person 2's" where it has none); captions1,
    captions2: the caption each person was generated with (its own, else the shared one)."""
    joints: np.ndarray
    rotations: np.ndarray
    fps: int = FPS
    start_frame: int = 0
    boundaries: list = field(default_factory=list)
    captions: list = field(default_factory=list)
    masks: list = field(default_factory=list)
    state: RolloutState | None = None
    captions1: list = field(default_factory=list)
    captions2: list = field(default_factory=list)
    cleanup: dict | None = None      # the clean-up pass of this call: {"frames", "ms_per_frame"}; None if off

    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[1])

    def save_npz(self, path: str | Path) -> None:
        np.savez_compressed(path, joints=self.joints.astype(np.float32),
                            rotations=self.rotations.astype(np.float32), fps=np.int32(self.fps),
                            start_frame=np.int32(self.start_frame),
                            boundaries=np.asarray(self.boundaries, dtype=np.int32),
                            captions=np.asarray(self.captions, dtype=str),
                            captions1=np.asarray(self.captions1 or self.captions, dtype=str),
                            captions2=np.asarray(self.captions2 or self.captions, dtype=str),
                            masks=np.asarray(self.masks, dtype=str))

    @classmethod
    def load_npz(cls, path: str | Path) -> "Motion":
        try:
            with np.load(path, allow_pickle=False) as d:
                joints = d["joints"]
                if joints.ndim != 4 or joints.shape[0] != 2 or joints.shape[2:] != (22, 3):
                    raise ValueError(f"joints has shape {joints.shape}, expected [2, T, 22, 3]")
                rots = d["rotations"] if "rotations" in d else np.tile(np.eye(3), joints.shape[:3] + (1, 1))
                caps = [str(c) for c in d["captions"]] if "captions" in d else []
                return cls(joints=joints, rotations=rots, fps=int(d["fps"]) if "fps" in d else FPS,
                           start_frame=int(d["start_frame"]) if "start_frame" in d else 0,
                           boundaries=[int(b) for b in d["boundaries"]] if "boundaries" in d else [0, joints.shape[1]],
                           captions=caps, masks=[str(c) for c in d["masks"]] if "masks" in d else [],
                           captions1=[str(c) for c in d["captions1"]] if "captions1" in d else list(caps),
                           captions2=[str(c) for c in d["captions2"]] if "captions2" in d else list(caps))
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not a motion npz from 'intercmdm generate' ({exc})") from None


class InterCMDMPipeline:
    def __init__(self, config: InterCMDMConfig, vae: TemporalVAE, dit: DSCausalDiT,
                 text_encoder: TextEncoder, *, latent_scale: float = 1.0, model_id: str = "",
                 device: str | torch.device = "cpu", source: str = ""):
        self.config = config
        self.device = torch.device(device)
        self.vae = vae.to(self.device).eval()
        self.dit = dit.to(self.device).eval()
        self.text_encoder = text_encoder
        self.latent_scale = float(latent_scale)
        self.model_id = model_id
        self.source = source
        self.precision = "fp32"          # the default engine's weight format (engine.PRECISIONS)

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_config(cls, config: InterCMDMConfig, seed: int = 0, text_encoder: TextEncoder | None = None,
                    device="cpu") -> "InterCMDMPipeline":
        """Random weights (tests, benchmarks)."""
        config.validate()
        torch.manual_seed(seed)
        vae, dit = TemporalVAE(config.vae), DSCausalDiT(config.dit)
        return cls(config, vae, dit, text_encoder or build_text_encoder(config.text),
                   model_id=f"random-{seed}", device=device, source="random weights")

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, device="cpu",
                        text_encoder: TextEncoder | None = None) -> "InterCMDMPipeline":
        config, tensors, extra, folder = load_checkpoint(path)
        vae, dit = TemporalVAE(config.vae), DSCausalDiT(config.dit)
        load_module_state(vae, tensors, "vae", folder)
        load_module_state(dit, tensors, "dit", folder)
        if text_encoder is None:
            try:
                text_encoder = build_text_encoder(config.text)
            except (OSError, ValueError, ImportError) as exc:
                raise CheckpointError(f"{folder}: its text encoder ({config.text.kind}) is unavailable: {exc}") from None
        return cls(config, vae, dit, text_encoder, latent_scale=float(extra.get("latent_scale", 1.0)),
                   model_id=model_id(folder), device=device, source=str(folder))

    def save(self, path: str | Path, extra: dict | None = None) -> Path:
        tensors = {**prefixed(self.vae, "vae"), **prefixed(self.dit, "dit")}
        return save_checkpoint(path, self.config, tensors, {"latent_scale": self.latent_scale, **(extra or {})})

    def engine(self, precision: str | None = None):
        """The KV-cached streaming engine for this pipeline's DiT, built once per precision (default
        `self.precision`, "fp32": the exact one; see engine.PRECISIONS) with the caller's torch thread
        count."""
        precision = precision or getattr(self, "precision", "fp32")
        engines = self.__dict__.setdefault("_engines", {})
        if precision not in engines:
            from .sampling.engine import StreamEngine
            engines[precision] = StreamEngine(self.dit, precision=precision, threads=torch.get_num_threads())
        return engines[precision]

    @property
    def block_frames(self) -> int:
        return self.config.block_frames

    # -- pieces ---------------------------------------------------------------------------------
    def encode_text(self, caption: str):
        tokens, mask = self.text_encoder.encode([caption])
        return tokens.to(self.device), mask.to(self.device)

    @torch.no_grad()
    def encode_features(self, features: np.ndarray) -> torch.Tensor:
        """Features [..., F, 262] -> DiT-space latents [..., ceil(F/4), d_z] (VAE mean / scale)."""
        x = torch.as_tensor(np.asarray(features), dtype=torch.float32, device=self.device)
        x, _ = pad_to_multiple(self.vae.normalizer.normalize(x), FRAMES_PER_LATENT)
        mu, _ = self.vae.encode(x)
        return mu / self.latent_scale

    @torch.no_grad()
    def decode_latents(self, latents: torch.Tensor):
        """DiT-space latents [..., T', d_z] -> (joints [..., 4T', 22, 3], rotations) in the canonical frame."""
        f = self.vae.normalizer.denormalize(self.vae.decode(latents.to(self.device) * self.latent_scale))
        joints, rots = feat.decode(f.double().cpu().numpy())
        return joints[..., :-1, :, :], rots[..., :-1, :, :, :]

    @torch.no_grad()
    def start_score(self, latents: torch.Tensor, decoder_state: dict | None = None) -> float:
        """The draw selection's score of a segment's first blocks (DiT-space latents [2, n*B, d_z]): the
        number of their decoded frames where a joint of one person is inside the other's torso
        (`motion.bodies.joint_in_torso`, the statistic of `eval physics`); 0 = the bodies stand clear.
        decoder_state: the take's streaming decoder after the frames before the segment
        (`StreamingDecoder.state_dict`), or None at a take's start. The decoder is causal, so these
        are the frames the take's decoder makes of the blocks."""
        if decoder_state is None:
            joints, _ = self.decode_latents(latents)
        else:
            dec = self.vae.streaming_decoder(batch=2, device=self.device)
            dec.load_state_dict(decoder_state)
            _, joints, _ = self._push_decode(dec, latents.to(self.device))
        return float(joint_in_torso(joints).sum())

    def _push_decode(self, decoder, latents: torch.Tensor):
        """DiT-space latents [2, n, d_z] through a streaming decoder -> (features [2, 4n, D] float64
        numpy, joints [2, 4n, 22, 3], rotations) in the canonical frame."""
        fn = self.vae.normalizer.denormalize(decoder.push(latents * self.latent_scale)).double().cpu().numpy()
        joints, rots = feat.decode(fn)
        return fn, joints[:, :-1], rots[:, :-1]

    # -- the main job -----------------------------------------------------------------------------
    @torch.no_grad()
    def generate(self, timeline: Timeline, *, steps: int | None = None, cfg_scale: float | None = None,
                 seed: int = 0, mask: str | None = None, delta: int | None = None, reactor: int | None = None,
                 observed: np.ndarray | None = None, observed_person: int = 1,
                 state: RolloutState | None = None, on_block: Callable | None = None,
                 on_progress: Callable | None = None, should_cancel: Callable | None = None,
                 engine: Callable | None = None, cached: bool = True, cleanup: bool | None = None,
                 start_candidates: int | None = None) -> Motion:
        """Generate (or, with `state`, extend) a take. See the module docstring of `sampling/rollout.py`
        for the semantics; `observed` [T, 22, 3] world joints selects reaction mode (the other person is
        the reactor). A segment may give each person its own caption (`text1`, `text2`; see
        timeline.py); person p then cross-attends to its own caption only. on_block(start_frame, joints
        [2, n, 22, 3]) streams the frames in order as they are clean, each call starting where the last
        one ended:
        12-frame blocks without the clean-up pass; with it, the first call has 12 - L frames (L =
        `cleanup.lookahead_frames`, the frames the pass holds back until the next block is decoded), then
        12 each, and the last L at the end of the call.
        engine: a denoiser factory; by default (`cached=True`) the KV-cached `engine.StreamEngine` in
        `self.precision` (fp32 unless set: equal to the reference to ~1e-7), `cached=False` runs the
        uncached reference sampler.
        cleanup: run the physical clean-up pass (`motion/cleanup.py`) on every decoded block before it
        is streamed and returned (default: the config's `cleanup.enabled`, on). It looks L frames past
        each block before it streams them (see on_block); at the end of the call it flushes them, so its
        state in `state.meta["cleanup"]` holds nothing back, and Extend continues it (blending the seam).
        In reaction mode the observed person is never changed. Only joints are cleaned; `rotations`
        stay the decoder's.
        start_candidates: every segment (of a new take or an Extend) is drawn from up to this many
        noises, and the first draw whose decoded bodies are not inside each other over its first
        `sampler.start_blocks` blocks is kept (`start_score`; `sampling/start.py`); default the config's
        `sampler.start_candidates` (8), 1 = off. Not in reaction mode.
        The choices are kept in `motion.state.meta["draws"]` (a new take's first segment's also in
        `meta["start"]`).
        Raises GenerationCancelled (with the blocks done so far delivered) and ValueError for bad input.
        """
        sc = self.config.sampler
        if engine is None and cached:
            engine = self.engine()
        steps = sc.steps if steps is None else int(steps)
        cfg_scale = sc.cfg_scale if cfg_scale is None else float(cfg_scale)
        if steps < 1 or steps > 1000:
            raise ValueError(f"steps: must be between 1 and 1000, got {steps}")
        if not np.isfinite(cfg_scale) or cfg_scale < 0:
            raise ValueError(f"cfg_scale: must be a non-negative number, got {cfg_scale}")
        if observed_person not in (1, 2):
            raise ValueError(f"observed_person: must be 1 or 2, got {observed_person}")
        start_candidates = check_start_candidates(sc.start_candidates if start_candidates is None
                                                  else start_candidates)
        bs = self.config.dit.block_size
        obs_latents, transform = None, None
        if state is not None:
            if state.meta.get("transform"):
                transform = _transform_from_meta(state.meta["transform"])
        elif observed is not None:
            obs_latents, transform = self._encode_observed(observed, timeline)
            if reactor is None:
                reactor = 3 - observed_person
            if reactor != 3 - observed_person:
                raise ValueError(f"reactor: with person {observed_person} observed, the reactor must be "
                                 f"{3 - observed_person}")
        if obs_latents is not None or (state is not None and state.observed is not None):
            # reaction mode: every segment under the reactive mask, the observed person held clean
            r = 3 - (state.observed_person if state is not None else observed_person)
            timeline = Timeline([replace(s, mask="reactive", delta=None, reactor=r) for s in timeline.segments])
        start_block = state.next_block if state is not None else 0
        decoder = self.vae.streaming_decoder(batch=2, device=self.device)
        if state is not None and state.decoder_state:
            decoder.load_state_dict({k: v.to(self.device) for k, v in state.decoder_state.items()})
        # the call's frames are known in advance: the joints and rotations go straight into their
        # final arrays (no list of blocks concatenated at the end, which held both at once)
        n_frames = sum(timeline.block_counts(self.block_frames)) * self.block_frames
        out_j = np.empty((2, n_frames, 22, 3), np.float32)
        out_r = np.empty((2, n_frames, 22, 3, 3), np.float32)
        filled = {"j": 0, "r": 0}
        cleaner = self._cleanup_pass(cleanup, state, observed_person if obs_latents is not None else None,
                                     transform)

        def block_cb(b, latents):
            fn, joints, rots = self._push_decode(decoder, latents)
            if transform is not None:
                joints = np.stack([transform.invert(joints[p], 0) for p in range(2)])
                rots = rots.copy()
                rots[:, :, 0] = transform.rotation.T @ rots[:, :, 0]
            r0 = filled["r"]
            out_r[:, r0:r0 + rots.shape[1]] = rots
            filled["r"] = r0 + rots.shape[1]
            if cleaner is not None:
                # the pass holds back the last lookahead_frames of each block until the next block
                # (or the flush below) is known: it streams what it has cleaned, in order
                joints = cleaner.push(joints, contacts=fn[:, :joints.shape[1], feat.CONTACT])
            emit(joints)

        def emit(joints):
            if joints.shape[1] == 0:
                return
            j0 = filled["j"]
            view = out_j[:, j0:j0 + joints.shape[1]]
            view[...] = joints
            filled["j"] = j0 + joints.shape[1]
            if on_block is not None:
                on_block(start_block * self.block_frames + j0, view)

        def flush():
            # the end of the call (or a cancel): the frames held back are cleaned without look-ahead
            # and streamed, so nothing stays held in the saved state
            if cleaner is not None and cleaner.held_frames:
                emit(cleaner.flush())

        def score(latents):
            # a segment's draw, scored after the frames decoded so far (nothing of a draw is decoded
            # by the take's decoder before it has passed)
            return self.start_score(latents, decoder.state_dict() if decoder.steps else None)

        # a take continues with the window it was started with (a state from before window_hop: the
        # hard crop), so that Extend equals the take in one call whatever the config says now
        hop = int(state.meta.get("window_hop", 1)) if state is not None else sc.window_hop
        st = state
        try:
            try:
                st = rollout(self.dit, self.encode_text, timeline, steps=steps, stagger=sc.stagger,
                             cfg_scale=cfg_scale, window_blocks=sc.window_blocks, window_hop=hop,
                             seed=seed, shift=sc.shift,
                             mask=mask, delta=delta, reactor=reactor, state=state, observed=obs_latents,
                             observed_person=observed_person, model_id=self.model_id, denoiser_factory=engine,
                             on_block=block_cb, on_step=on_progress, should_cancel=should_cancel,
                             start_candidates=start_candidates, score_start=score,
                             start_blocks=sc.start_blocks, first_alone=sc.first_block_alone)
            except GenerationCancelled:
                flush()                            # the blocks done so far are all delivered
                raise
            flush()
        finally:
            if st is not None:
                st.meta["window_hop"] = hop
                st.decoder_state = decoder.state_dict()
                if cleaner is not None:
                    st.meta["cleanup"] = cleaner.state_dict()
        if transform is not None and state is None:
            st.meta["transform"] = _transform_to_meta(transform)
        joints, rots = out_j[:, :filled["j"]], out_r[:, :filled["r"]]
        assert filled["r"] == (st.next_block - start_block) * self.block_frames == joints.shape[1]
        caps = [segment_captions(s) for s in st.segments]
        return Motion(joints=joints, rotations=rots, start_frame=start_block * self.block_frames,
                      boundaries=[b * self.block_frames for b in st.boundaries],
                      captions=[c[0] for c in caps], masks=[s["mask"] for s in st.segments],
                      state=st, captions1=[c[1] for c in caps], captions2=[c[2] for c in caps],
                      cleanup=None if cleaner is None else
                      {"frames": cleaner.frames, "ms_per_frame": cleaner.ms_per_frame})

    def _cleanup_pass(self, cleanup: bool | None, state: RolloutState | None, observed_person, transform):
        """The clean-up pass of one generate call, or None when it is off. Extend continues the one
        saved in the state; reaction mode keeps the observed person fixed; the floor is that of the
        frame the joints come out in (the observed motion's world frame in reaction mode)."""
        from .motion.cleanup import Cleanup
        on = self.config.cleanup.enabled if cleanup is None else bool(cleanup)
        if not on:
            return None
        if state is not None and state.meta.get("cleanup"):
            return Cleanup.from_state(state.meta["cleanup"], self.config.cleanup)
        if state is not None and state.observed_person:
            observed_person = state.observed_person
        fixed = () if observed_person is None else (int(observed_person) - 1,)
        floor = float(transform.floors[0]) if transform is not None else 0.0
        return Cleanup(self.config.cleanup, fixed=fixed, floor=floor, fps=FPS)

    def _encode_observed(self, observed: np.ndarray, timeline: Timeline):
        obs = np.asarray(observed, dtype=np.float64)
        if obs.ndim != 3 or obs.shape[1:] != (22, 3):
            raise ValueError(f"observed: expected joints [T, 22, 3], got {obs.shape}")
        if not np.isfinite(obs).all():
            raise ValueError("observed: joints contain NaN or infinite values")
        bs, bf = self.config.dit.block_size, self.block_frames
        need = sum(timeline.block_counts(bf)) * bf
        if obs.shape[0] - 1 < need - bf:
            raise ValueError(f"observed: the given motion has {obs.shape[0]} frames "
                             f"({obs.shape[0] / FPS:.1f} s) but the timeline needs {need} ({need / FPS:.1f} s); "
                             f"shorten the timeline or give a longer observed motion")
        canon, transform = feat.canonicalize_single(obs)
        f = feat.encode(canon)
        blocks = -(-f.shape[0] // bf)
        pad = blocks * bf - f.shape[0]
        if pad:
            f = np.concatenate([f, np.repeat(f[-1:], pad, axis=0)], axis=0)
        lat = self.encode_features(f)
        assert lat.shape[0] % bs == 0
        return lat, transform


def _transform_to_meta(tr) -> dict:
    return {"rotation": np.asarray(tr.rotation).tolist(), "origin": np.asarray(tr.origin).tolist(),
            "floors": list(tr.floors)}


def _transform_from_meta(d: dict):
    return feat.CanonicalTransform(rotation=np.asarray(d["rotation"]), origin=np.asarray(d["origin"]),
                                   floors=tuple(d["floors"]))
