"""The `intercmdm` command.

    intercmdm generate --timeline T.json --out M.npz [--checkpoint C] [--mask K] [--delta N]
                       [--reactor R] [--steps N] [--cfg W] [--seed S] [--observed M.npz] [--no-cleanup]

Every sub-command prints a clear `error: ...` line and exits with status 2 on bad input; none shows a
traceback for a user mistake.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..model.masks import MASK_KINDS
from ..runtime import single_malloc_arena

_COMMANDS = {}


def command(name, help_text):
    def deco(fn):
        _COMMANDS[name] = (fn, help_text)
        return fn
    return deco


def _positive_int(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def add_generate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the bundled demo)")
    p.add_argument("--mask", choices=MASK_KINDS, default=None,
                   help="mask for segments that set none (default simultaneous)")
    p.add_argument("--delta", type=_positive_int, default=None,
                   help="leader-follower window in latent tokens (1 token = 4 frames)")
    p.add_argument("--reactor", type=int, choices=(1, 2), default=None, help="reacting person (reactive mask)")
    p.add_argument("--steps", type=_positive_int, default=None, help="denoising steps per block")
    p.add_argument("--cfg", type=float, default=None, help="classifier-free guidance scale")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu, cuda, or auto")
    p.add_argument("--no-cleanup", action="store_true",
                   help="skip the physical clean-up pass (feet, floor, rigid limbs, no body inside the other)")
    p.add_argument("--start-candidates", type=_positive_int, default=None,
                   help="draw each segment from up to N noises and keep the first draw whose bodies "
                   "stand clear of each other (default: the checkpoint's, 8; 1 = off)")


def resolve_device(name: str) -> str:
    import torch
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device: CUDA is not available on this machine; use --device cpu")
    return name


@command("generate", "generate a two-person motion from a caption timeline")
def cmd_generate(argv):
    p = argparse.ArgumentParser(prog="intercmdm generate", description="Generate motion from a timeline JSON.")
    p.add_argument("--timeline", required=True, help='JSON: {"segments": [{"text": ..., "seconds": ...}]}; '
                   'a segment may give each person its own caption ("text1", "text2")')
    p.add_argument("--out", required=True, help="output motion .npz")
    add_generate_args(p)
    p.add_argument("--observed", default=None, help="motion .npz whose person --observed-person is given "
                   "(reaction mode: only the other person is generated)")
    p.add_argument("--observed-person", type=int, choices=(1, 2), default=1)
    p.add_argument("--state-out", default=None, help="save the rollout state here (to extend later)")
    p.add_argument("--extend", default=None, help="continue from a saved rollout state")
    from ..sampling.engine import PRECISIONS
    p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                   help="the streaming engine's weight format: fp32 (exact, default), bf16 (AMX / "
                   "AVX-512-BF16 CPUs, GPUs), fp16 (GPUs), int8 (CPUs; docs/ENGINE.md)")
    a = p.parse_args(argv)

    from tqdm import tqdm

    from ..pipeline import InterCMDMPipeline, Motion
    from ..sampling.rollout import RolloutState
    from ..timeline import load_timeline

    timeline = load_timeline(a.timeline)
    out = Path(a.out)
    if out.parent and not out.parent.exists():
        raise ValueError(f"--out: folder {out.parent} does not exist")
    observed = None
    if a.observed:
        observed = Motion.load_npz(a.observed).joints[a.observed_person - 1]
    state = RolloutState.load(a.extend) if a.extend else None
    pipe = InterCMDMPipeline.from_checkpoint(a.checkpoint, device=resolve_device(a.device))
    pipe.precision = a.precision
    bar = tqdm(total=1, desc="generate", unit="step", dynamic_ncols=True)

    def progress(done, total):
        bar.total = total
        bar.n = done
        bar.refresh()

    t0 = time.time()
    motion = pipe.generate(timeline, steps=a.steps, cfg_scale=a.cfg, seed=a.seed, mask=a.mask,
                           delta=a.delta, reactor=a.reactor, observed=observed,
                           observed_person=a.observed_person, state=state, on_progress=progress,
                           cleanup=False if a.no_cleanup else None, start_candidates=a.start_candidates)
    bar.close()
    motion.save_npz(out)
    if a.state_out:
        motion.state.save(a.state_out)
    start = motion.state.meta.get("start") if motion.state is not None else None
    note = ""
    if start and start["variant"]:
        note = f"; first block: noise variant {start['variant']} (the seed's own put the bodies inside each other)"
    print(f"wrote {out}: {motion.num_frames} frames ({motion.num_frames / motion.fps:.1f} s), "
          f"{len(timeline.segments)} segment(s), {time.time() - t0:.1f} s{note}")
    return 0


def _register_optional():
    """Sub-commands that live in their own modules register themselves on import."""
    root = __package__.rpartition(".")[0]      # the core package (this module lives in its cli/)
    for mod in ("train", "eval.commands", "data.cmu", "cli.demo", "cli.bench"):
        try:
            __import__(f"{root}.{mod}", fromlist=["_"])
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith(root + "." + mod.split(".")[0]):
                continue
            raise


def main(argv=None) -> int:
    single_malloc_arena()                 # our own process: one malloc arena (runtime.py)
    argv = list(sys.argv[1:] if argv is None else argv)
    _register_optional()
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: intercmdm <command> [options]\n\ncommands:")
        for name, (_, help_text) in sorted(_COMMANDS.items()):
            print(f"  {name:14s} {help_text}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in _COMMANDS:
        print(f"error: unknown command {name!r}; run 'intercmdm --help'", file=sys.stderr)
        return 2
    try:
        return int(_COMMANDS[name][0](rest) or 0)
    except KeyboardInterrupt:
        print("cancelled", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
