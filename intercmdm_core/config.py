"""One config for the whole model: VAE, DiT, text encoder, sampler and the clean-up pass.

Every piece is a plain dataclass; `InterCMDMConfig` bundles them and round-trips through JSON.
The JSON travels with every checkpoint (see `checkpoint.py`).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

FPS = 30                 # every motion in this project is 30 fps
FRAMES_PER_LATENT = 4    # the VAE's temporal downsampling
FEATURE_DIM = 262        # InterHuman per-person features


@dataclass
class VAEConfig:
    """Causal temporal motion VAE (supplement A.1)."""
    in_dim: int = FEATURE_DIM
    latent_dim: int = 64          # d_z
    width: int = 512              # channels of every conv
    kernel_size: int = 3
    downsample: int = 4           # two stride-2 stages
    kl_weight: float = 1e-4       # lambda_KL (lambda_rec = 1)
    root_relative: bool = False   # normalise joints 1..21 relative to the root (docs/DESIGN.md, VAE)
    # > 0: the decoder's joints keep fixed bone lengths (docs/DESIGN.md, VAE, "Rigid bones"): each bone
    # keeps its decoded direction, at the mean length decoded over the take's first rigid_latents
    # latent steps (4 frames each). 0: every joint's decoded position as it is (v1-v3 checkpoints).
    rigid_latents: int = 0

    @classmethod
    def base(cls) -> "VAEConfig":
        return cls()

    @classmethod
    def demo(cls) -> "VAEConfig":
        return cls(width=192)

    @classmethod
    def tiny(cls) -> "VAEConfig":
        return cls(width=32, latent_dim=16)


@dataclass
class DiTConfig:
    """DS-Causal-DiT (supplement A.2/A.3). `base()` is the paper's Base: 76.5M parameters."""
    latent_dim: int = 64          # d_z, must equal VAEConfig.latent_dim
    hidden: int = 512
    layers: int = 8
    heads: int = 4
    ffn_mult: int = 2             # FFN d -> 2d -> d (what the paper's parameter counts pin down)
    block_size: int = 3           # B latent steps per block (= 12 frames)
    text_dim: int = 768           # width of the text encoder's word tokens
    separate_weights: bool = True  # per-person weights (the paper's choice)
    freq_dim: int = 256           # sinusoidal embedding width of the noise level
    rope_base: float = 10000.0
    cond_dropout: float = 0.1     # probability of dropping the text during training (for CFG)

    @classmethod
    def base(cls) -> "DiTConfig":
        return cls()

    @classmethod
    def demo(cls) -> "DiTConfig":
        return cls(hidden=192, layers=4, heads=4, text_dim=384)

    @classmethod
    def tiny(cls) -> "DiTConfig":
        return cls(latent_dim=16, hidden=32, layers=2, heads=2, text_dim=16, freq_dim=32)


@dataclass
class TextConfig:
    """Which text encoder produces the word-level tokens (see `model/text.py`)."""
    kind: str = "distilbert"      # distilbert | minilm | random
    max_tokens: int = 32
    model_path: str | None = None  # local folder for DistilBERT weights
    dim: int = 768                # output width; must equal DiTConfig.text_dim

    @classmethod
    def base(cls) -> "TextConfig":
        return cls()

    @classmethod
    def demo(cls) -> "TextConfig":
        return cls(kind="minilm", dim=384)

    @classmethod
    def tiny(cls) -> "TextConfig":
        return cls(kind="random", dim=16, max_tokens=12)


MAX_START_CANDIDATES = 64


def check_start_candidates(value, what: str = "start_candidates") -> int:
    """A start-selection draw count (`sampler.start_candidates`): a whole number from 1 to 64."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_START_CANDIDATES:
        raise ValueError(f"{what}: must be a whole number from 1 to {MAX_START_CANDIDATES}, got {value!r}")
    return value


MAX_START_BLOCKS = 250         # 100 s: the draw selection scores at most this many blocks of a segment


@dataclass
class SamplerConfig:
    """Block-wise flow-matching sampler with the pyramid schedule (section 3.4, A.2)."""
    steps: int = 50               # Euler steps each block takes from noise to clean
    stagger: int = 2              # s: block b starts s steps after block b-1
    cfg_scale: float = 3.0
    window_blocks: int = 25       # attended context: 25 blocks = 75 tokens = 300 frames (trained length)
    # the view's bottom moves in hops of this many blocks on a grid anchored at each segment's start
    # (sampler.view_bottom; 1 = the hard crop, moving with every block). 10 = the blocks in flight at
    # 20 steps and stagger 2: a segment's first block sees 15 clean blocks (180 frames), the view grows
    # to the window and then hops; measured: B/NB unchanged, context recomputed once per hop instead of
    # once per block (docs/ENGINE.md, "The window"). A config without the field gets this default.
    window_hop: int = 10
    shift: float = 1.0            # time-shift of the flow schedule (1 = uniform steps)
    # every segment is drawn from up to this many noises, and the first draw whose bodies are not
    # inside each other over its first start_blocks blocks is kept (sampling/start.py); 1 = off. A
    # seed whose own draws are clean is unchanged. 15 blocks = 6 s: scoring only the first 2.4 s (6)
    # let bodies meet later in the take (the demo model's card, "Draws scored over 6 s").
    start_candidates: int = 8
    start_blocks: int = 15
    # without the draw selection (start_candidates 1: the fastest first frame), the first segment of
    # a call runs its first block alone before the rest of its pyramid where that is exact
    # (simultaneous and independent masks; sampler.first_alone_applies): the same latents, the first
    # block sooner, about `steps` narrow forwards more (docs/ENGINE.md, "The first block alone")
    first_block_alone: bool = True

    @classmethod
    def base(cls) -> "SamplerConfig":
        return cls()

    @classmethod
    def demo(cls) -> "SamplerConfig":
        # the bundled model's settings, chosen on 36 caption seeds (its model card, "Sampler settings")
        return cls(steps=10, cfg_scale=2.5)

    @classmethod
    def tiny(cls) -> "SamplerConfig":
        return cls(steps=4, stagger=1, cfg_scale=2.0, window_blocks=6, window_hop=2, start_blocks=6)


@dataclass
class TrainConfig:
    """Block-wise flow-matching objective (section 3.4) and training defaults (SPEC section 1)."""
    mask_probs: tuple = (0.6, 0.2, 0.1, 0.1)   # simultaneous, reactive, leader_follower, independent
    delta_min: int = 10
    delta_max: int = 30
    swap_prob: float = 0.5
    own_caption_prob: float = 0.5  # examples with per-person captions: share of steps that use them
    # also the per-person captions of the CMU pairs whose two people do the same thing (the same
    # phrasings for both: handshake, synchronized walks, squats); off = the data demo v4 was trained on
    symmetric_own_captions: bool = False
    # DiT: this many pairs of two straight single walks set side by side, captioned as the synchronized
    # walk (data.cmu.side_walk_pairs; the real data has 2 s of it); 0: none
    side_walk_pairs: int = 0
    # DiT: weight of the torso-intrusion term (train.torso_intrusion; docs/DESIGN.md, "Training"): the
    # clean latents the DiT's prediction implies are decoded, and a joint may come no closer to the
    # other's torso joints than it does in the decoded truth (nor than 0.10 m). 0: the paper's loss.
    intrusion_weight: float = 0.0
    intrusion_max_level: float = 1.0  # the decoded terms weigh (1 - t / this)^2 per block, 0 above this noise level
    # DiT: weight of the pair-distance term (train.pair_distance_term): InterGen's joint-distance map, two-sided,
    # over the joint pairs of the two people closer than `distance_far` metres in the truth. 0: off.
    distance_weight: float = 0.0
    distance_far: float = 1.0
    # DiT: how much the real two-person takes ("pairs": the CMU pairs) weigh in a real batch against each
    # other source (salsa), which weighs 1 whatever its length; 1: every source the same
    pairs_weight: float = 1.0
    # DiT: weight of the sway term (train.pelvis_sway_term): the squared error of each person's slow pelvis
    # ground acceleration on the decoded prediction, with the intrusion term's noise weighting. 0: off.
    sway_weight: float = 0.0
    # DiT: put every training crop with person 2 on person 1's left at its first frame (the mirror image
    # where it is not; train.side_canonical), so that a take's first block need not choose a side
    canonical_side: bool = False
    seq_frames: int = 300          # clip or pad (InterHuman 300, Inter-X 156)
    lr: float = 1e-4
    batch_size: int = 64
    epochs: int = 500
    vae_lr: float = 2e-4
    vae_batch_size: int = 256
    vae_epochs: int = 50
    vae_clip_frames: int = 64
    vae_clip_stride: int = 10
    # VAE training options beyond the paper (off by default; the demo uses vae_pos_weight, docs/DESIGN.md):
    vae_turn_aug: bool = False     # turn each training window by a random angle about +y
    vae_shift_aug: float = 0.0     # and move it on the ground by a random offset within this radius (m)
    vae_pos_weight: float = 1.0    # weight of the 66 position features in the reconstruction term
    vae_root_weight: float = 0.0   # weight of the root's 3 position features instead (0: vae_pos_weight)
    vae_vel_weight: float = 0.0    # weight of the frame-to-frame change of the error (anti-jitter term)
    vae_bone_aug: float = 0.0      # BVH data: extra copies with limb lengths scaled within +-this fraction
    vae_decoder_only: bool = False  # fine-tune the decoder only (needs --init): latents, DiT stay valid
    vae_bone_weight: float = 0.0   # weight of the decoded bone lengths' squared error (cm^2)
    vae_acc_weight: float = 0.0    # weight of the squared second difference of the position error (cm^2)
    vae_joint_weight: float = 0.0  # weight of the decoded joints' squared position error (cm^2, what MPJPE measures)
    vae_floor_weight: float = 0.0  # weight of the decoded joints' squared depth under the floor (cm^2)
    vae_foot_weight: float = 0.0   # weight of the planted feet's squared motion error per frame (cm^2)
    vae_travel_weight: float = 0.0 # weight of the pelvis's squared ground-travel error over 8 frames (cm^2)
    vae_sway_weight: float = 0.0   # weight of the squared error of the pelvis's slow ground acceleration (cm^2)
    vae_latent_noise: float = 0.0  # train the decoder on mu + this x latent std x N(0, 1) (robust decoding)
    vae_warmup_steps: int = 0      # linear lr warm-up over this many VAE steps (0: none, as before)
    grad_clip: float = 1.0
    lr_milestones: tuple = (0.5, 0.75)   # lr x0.1 at these fractions of the run ("twice", the paper)


@dataclass
class CleanupConfig:
    """The physical clean-up pass run after decoding (`motion/cleanup.py`, docs/DESIGN.md). A
    checkpoint config without this section gets these defaults (on)."""
    enabled: bool = True           # run the pass in generate, demo, the worker and the add-on
    smooth: bool = True            # jitter: local quadratic fit
    smooth_half_window: int = 4    # frames each side (ahead: at most lookahead_frames)
    lookahead_frames: int = 4      # each block's last frames are held back and streamed with the next block
    correction_half_window: int = 6    # the second smoothing fits the body's corrections over this many frames each side
    seam_blend_frames: int = 6     # a block starts where the previous one ended, blending over these frames
    adaptive_smoothing: bool = True    # smooth only motion that is noisy (clean mocap passes unsmoothed)
    noise_low: float = 2.0         # noise estimate (mm/frame) below which nothing is smoothed
    noise_high: float = 3.5        # ... above which the smoothing is full
    noise_blocks: int = 4          # the estimate is the mean over this many blocks
    rigid: bool = True             # fixed bone lengths, forward kinematics
    floor: bool = True             # raise the body where a joint is under the floor
    separate: bool = True          # no body inside the other (roots apart, wrists out of torsos)
    feet: bool = True              # plant feet with two-bone leg IK
    contact_heights: tuple = (0.12, 0.05)   # a foot joint may be planted below these heights: ankle, toe (m)
    contact_speed: float = 0.6     # ... and slower than this (m/s, horizontal)
    model_contact_speed: float = 1.5   # ... or slower than this where the model's contact feature says so
    contact_hysteresis: float = 0.03   # a planted joint stays planted until it is this much higher (m)
    max_lock_drift: float = 0.20   # ... or the motion has moved this far from where it is planted (m)
    release_speed: float = 1.3     # ... or the motion's foot moves faster than this (m/s)
    creep_speed: float = 0.15      # a planted joint follows the motion's drift up to this speed (m/s)
    swing_clearance: bool = True   # a foot joint moving fast rises to the contact height instead of sliding
    swing_speed: float = 0.5       # ... from this speed (m/s), fully at twice it
    swing_margin: float = 0.03     # ... to this much above the contact height (m)
    lock_blend_frames: int = 6     # a released lock blends back to the motion over these frames
    release_stretch: float = 0.98  # a lock lets go when the hip-ankle distance passes this share of the leg
    min_pelvis_gap: float = 0.42   # the pelvises stay at least this far apart on the ground (m)
    separation_attack: float = 1.5     # how fast the roots may be pushed apart (m/s)
    separation_release: float = 0.5    # how fast a separation push may relax (m/s)
    separation_turn: float = 0.05      # how fast the push direction follows the pair (share per frame)
    separation_turn_apart: float = 0.5 # ... plus this much once they are 0.3 m apart (dancers turning)
    overlap_tolerance: float = 0.03    # body capsules may touch this deep (soft bodies in contact) (m)
    separation_margin: float = 0.03    # the push goes this much beyond what is needed (m)
    hand_contact: float = 0.10     # a hand this close to the other's hand or body is a contact to keep (m)


_SECTIONS = {"vae": VAEConfig, "dit": DiTConfig, "text": TextConfig, "sampler": SamplerConfig,
             "train": TrainConfig, "cleanup": CleanupConfig}


@dataclass
class InterCMDMConfig:
    vae: VAEConfig = field(default_factory=VAEConfig)
    dit: DiTConfig = field(default_factory=DiTConfig)
    text: TextConfig = field(default_factory=TextConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    cleanup: CleanupConfig = field(default_factory=CleanupConfig)

    @classmethod
    def preset(cls, name: str) -> "InterCMDMConfig":
        if name not in ("base", "demo", "tiny"):
            raise ValueError(f"preset: unknown preset {name!r}; choose base, demo or tiny")
        cfg = cls(vae=getattr(VAEConfig, name)(), dit=getattr(DiTConfig, name)(),
                  text=getattr(TextConfig, name)(), sampler=getattr(SamplerConfig, name)())
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if self.vae.latent_dim != self.dit.latent_dim:
            raise ValueError(f"config: vae.latent_dim={self.vae.latent_dim} != dit.latent_dim={self.dit.latent_dim}")
        if self.text.dim != self.dit.text_dim:
            raise ValueError(f"config: text.dim={self.text.dim} != dit.text_dim={self.dit.text_dim}")
        if self.dit.hidden % self.dit.heads or (self.dit.hidden // self.dit.heads) % 2:
            raise ValueError("config: dit.hidden must split into heads of even width (RoPE)")
        if self.vae.downsample != FRAMES_PER_LATENT:
            raise ValueError("config: vae.downsample must be 4")
        hop, win = self.sampler.window_hop, self.sampler.window_blocks
        if not isinstance(hop, int) or isinstance(hop, bool) or not 1 <= hop <= win:
            raise ValueError(f"config: sampler.window_hop must be a whole number from 1 to "
                             f"sampler.window_blocks ({win}), got {hop!r}")
        check_start_candidates(self.sampler.start_candidates, "config: sampler.start_candidates")
        sb = self.sampler.start_blocks
        if not isinstance(sb, int) or isinstance(sb, bool) or not 1 <= sb <= MAX_START_BLOCKS:
            raise ValueError(f"config: sampler.start_blocks must be a whole number from 1 to "
                             f"{MAX_START_BLOCKS}, got {sb!r}")

    @property
    def block_frames(self) -> int:
        return self.dit.block_size * FRAMES_PER_LATENT

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "InterCMDMConfig":
        if not isinstance(data, dict):
            raise ValueError("config: expected a JSON object")
        kwargs = {}
        for name, klass in _SECTIONS.items():
            section = data.get(name, {})
            if not isinstance(section, dict):
                raise ValueError(f"config: section {name!r} must be an object")
            known = {f.name for f in fields(klass)}
            unknown = set(section) - known
            if unknown:
                raise ValueError(f"config: unknown keys in {name!r}: {sorted(unknown)}")
            values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in section.items()}
            kwargs[name] = klass(**values)
        cfg = cls(**kwargs)
        cfg.validate()
        return cfg

    @classmethod
    def from_json(cls, text: str) -> "InterCMDMConfig":
        return cls.from_dict(json.loads(text))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> "InterCMDMConfig":
        return cls.from_json(Path(path).read_text())
