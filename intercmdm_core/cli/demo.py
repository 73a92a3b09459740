"""`intercmdm demo`: from a caption timeline to two animated characters you can watch, in one command.

    intercmdm demo [--timeline T.json] [--out out/demo] [--mask K] [--seed S] [--checkpoint C | --tiny]
                   [--rig mannequin|rigify] [--frames-only] [--resolution WxH] [--render-frames N]
                   [--video auto|mp4|gif|none] [--verbose]

Phases (each with a progress bar; the wall time of each is printed at the end):

1. generate: the timeline (default ``presets/timelines/demo.json``: a greeting, then salsa with
   person 1 leading, then a walk side by side) through ``InterCMDMPipeline.generate`` with the bundled
   demo checkpoint (``--checkpoint DIR`` for another, ``--tiny`` for random tiny weights: tests);
2. scene: a fresh Blender scene headless through the ``bpy`` module (``addon/scene.py``): the two
   people (mannequins, or Rigify metarigs with ``--rig rigify``) retargeted, ground, sun, camera,
   caption markers, the frame range;
3. save: ``<out>/demo.blend``;
4. export: ``<out>/demo.npz`` (the motion, as ``intercmdm generate`` writes it) and
   ``<out>/person1.bvh``, ``<out>/person2.bvh`` (Blender's BVH exporter, ``addon/export.py``);
5. sheet: ``--render-frames`` frames spread over the take rendered with Workbench to
   ``<out>/frames/frame_NNNN.png`` and composed into ``<out>/sheet.png``;
6. video: the whole take as ``<out>/demo.mp4`` through Blender's FFMPEG output (every 2nd frame,
   15 fps, real time), or, where this Blender has no video encoder (or ``--video gif``), an animated
   ``<out>/demo.gif`` (every 3rd frame, 10 fps; written by the small encoder below).
``--frames-only`` stops after phase 4 (no rendering). Blender's own console output goes to
``<out>/blender.log`` (``--verbose`` shows it instead).

How bpy is reached: this module never imports bpy at module level (no module of ``intercmdm_core``
does). The command imports bpy inside the function and then the ``addon`` package that sits next to
``intercmdm_core/`` in the repository (and in the built extension): the repository root (the parent
of this package's folder) is put at the front of ``sys.path`` and ``addon.scene`` / ``addon.export``
are imported from there. A missing bpy (``tools/setup.sh`` not run) or an installed copy of
``intercmdm_core`` without the ``addon/`` folder next to it is reported as a one-line error.

The image helpers here (``compose_sheet``, ``quantize``, ``encode_gif``) are numpy only.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import numpy as np

from .main import _positive_int, command
from ..model.masks import MASK_KINDS
from ..resources import PRESETS_DIR

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_TIMELINE = PRESETS_DIR / "timelines" / "demo.json"
DEFAULT_RESOLUTION = (640, 360)
VIDEO_STEP = 2           # MP4: every 2nd frame (15 fps)
GIF_STEP = 3             # GIF: every 3rd frame (10 fps)
SHEET_GUTTER = 4         # pixels between the frames of the sheet
SHEET_BACKGROUND = (1.0, 1.0, 1.0)


# ----------------------------------------------------------------------------- numpy image helpers

def compose_sheet(images, columns: int | None = None, gutter: int = SHEET_GUTTER,
                  background=SHEET_BACKGROUND) -> np.ndarray:
    """Tile images (each float ``[H, W, C]``, all the same size) row by row into one
    ``[rows*H + (rows+1)*g, cols*W + (cols+1)*g, C]`` sheet. ``columns`` default: up to 4."""
    images = [np.asarray(a, dtype=np.float32) for a in images]
    if not images:
        raise ValueError("compose_sheet: no images")
    h, w, c = images[0].shape
    if any(a.shape != (h, w, c) for a in images):
        raise ValueError("compose_sheet: the images differ in size")
    cols = max(1, min(len(images), columns or 4))
    rows = -(-len(images) // cols)
    g = int(gutter)
    bg = np.ones(c, np.float32)
    bg[:min(3, c)] = np.asarray(background, np.float32)[:min(3, c)]
    sheet = np.tile(bg, (rows * h + (rows + 1) * g, cols * w + (cols + 1) * g, 1))
    for i, a in enumerate(images):
        r, k = divmod(i, cols)
        y, x = g + r * (h + g), g + k * (w + g)
        sheet[y:y + h, x:x + w] = a
    return sheet


def _palette() -> np.ndarray:
    """256 RGB entries: the 6x6x6 colour cube, then 40 greys."""
    lv = np.arange(6) * 51
    cube = np.stack(np.meshgrid(lv, lv, lv, indexing="ij"), -1).reshape(-1, 3)
    greys = np.repeat(np.round(np.linspace(0, 255, 42)[1:-1]).astype(int)[:, None], 3, 1)
    return np.concatenate([cube, greys]).astype(np.uint8)


PALETTE = _palette()


def quantize(rgb: np.ndarray) -> np.ndarray:
    """uint8 ``[..., 3]`` -> palette indices uint8 ``[...]`` (nearest of the cube or the greys)."""
    x = np.asarray(rgb).astype(np.int32)
    q = np.clip((x + 25) // 51, 0, 5)
    cube_i = q[..., 0] * 36 + q[..., 1] * 6 + q[..., 2]
    cube_err = np.sum((x - q * 51) ** 2, -1)
    greys = PALETTE[216:, 0].astype(np.int32)
    m = x.mean(-1)
    gi = np.clip(np.searchsorted(greys, m), 1, len(greys) - 1)
    gi = np.where(np.abs(greys[gi - 1] - m) < np.abs(greys[gi] - m), gi - 1, gi)
    grey_err = np.sum((x - greys[gi][..., None]) ** 2, -1)
    return np.where(grey_err < cube_err, 216 + gi, cube_i).astype(np.uint8)


def _lzw(indices: bytes, min_size: int = 8) -> bytes:
    """GIF's variable-length LZW of palette indices (codes up to 12 bits, a clear code when full)."""
    clear, eoi = 1 << min_size, (1 << min_size) + 1
    out = bytearray()
    acc = nbits = 0

    def put(code, size):
        nonlocal acc, nbits
        acc |= code << nbits
        nbits += size
        while nbits >= 8:
            out.append(acc & 0xFF)
            acc >>= 8
            nbits -= 8

    size, nxt, table = min_size + 1, eoi + 1, {}
    put(clear, size)
    if not indices:
        put(eoi, size)
        return bytes(out) + (bytes([acc & 0xFF]) if nbits else b"")
    code = indices[0]
    for b in indices[1:]:
        key = (code << 8) | b
        found = table.get(key)
        if found is not None:
            code = found
            continue
        put(code, size)
        table[key] = nxt
        nxt += 1
        if nxt > (1 << size) and size < 12:
            size += 1
        if nxt >= 4095:
            put(clear, size)
            size, nxt, table = min_size + 1, eoi + 1, {}
        code = b
    put(code, size)
    put(eoi, size)
    if nbits:
        out.append(acc & 0xFF)
    return bytes(out)


def encode_gif(frames, fps: float = 10.0, loop: bool = True) -> bytes:
    """An animated GIF89a of ``frames`` (uint8 ``[N, H, W, 3]`` or a list of ``[H, W, 3]``) with the
    fixed 256-colour palette ``PALETTE``; frame delay ``round(100 / fps)`` centiseconds."""
    frames = [np.asarray(f) for f in frames]
    if not frames:
        raise ValueError("encode_gif: no frames")
    h, w = frames[0].shape[:2]
    if not (0 < w < 65536 and 0 < h < 65536):
        raise ValueError(f"encode_gif: bad size {w}x{h}")
    delay = max(2, int(round(100.0 / float(fps))))
    head = bytearray(b"GIF89a")
    head += w.to_bytes(2, "little") + h.to_bytes(2, "little") + bytes([0xF7, 0, 0])
    head += PALETTE.tobytes()
    if loop:
        head += b"\x21\xFF\x0BNETSCAPE2.0\x03\x01\x00\x00\x00"
    parts = [bytes(head)]
    for f in frames:
        if f.shape[:2] != (h, w):
            raise ValueError("encode_gif: the frames differ in size")
        if f.dtype != np.uint8:
            f = np.clip(np.round(np.asarray(f, np.float64) * 255.0), 0, 255).astype(np.uint8)
        data = _lzw(quantize(f[..., :3]).tobytes())
        blk = bytearray(b"\x21\xF9\x04\x00" + delay.to_bytes(2, "little") + b"\x00\x00")
        blk += b"\x2C\x00\x00\x00\x00" + w.to_bytes(2, "little") + h.to_bytes(2, "little") + b"\x00"
        blk += b"\x08"
        for i in range(0, len(data), 255):
            chunk = data[i:i + 255]
            blk += bytes([len(chunk)]) + chunk
        blk += b"\x00"
        parts.append(bytes(blk))
    parts.append(b"\x3B")
    return b"".join(parts)


# ----------------------------------------------------------------------------- the command

def parse_resolution(text: str) -> tuple:
    """``"WxH"`` or ``"W"`` (then H = W * 9 / 16) -> (W, H), both even and at least 16."""
    t = str(text).lower().replace("*", "x")
    try:
        if "x" in t:
            w, h = (int(v) for v in t.split("x", 1))
        else:
            w = int(t)
            h = int(round(w * 9 / 16))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH or W, got {text!r}") from None
    w, h = w + (w % 2), h + (h % 2)          # H.264 needs even sizes
    if not (16 <= w <= 7680 and 16 <= h <= 4320):
        raise argparse.ArgumentTypeError(f"must be between 16x16 and 7680x4320, got {w}x{h}")
    return w, h


def _resolve_timeline(text: str | None) -> Path:
    if text is None:
        return DEFAULT_TIMELINE
    p = Path(text).expanduser()
    if not p.exists() and not p.suffix:
        preset = PRESETS_DIR / "timelines" / f"{text}.json"
        if preset.is_file():
            return preset
    if not p.is_file():
        raise FileNotFoundError(f"--timeline: no such file: {p}"
                                + ("" if p.exists() else f" (shipped timelines: "
                                   f"{', '.join(sorted(q.stem for q in (PRESETS_DIR / 'timelines').glob('*.json')))})"))
    return p


def _import_blender():
    """bpy plus ``addon.scene`` / ``addon.export`` from the repository (see the module docstring)."""
    try:
        import bpy  # noqa: F401
    except ImportError as exc:
        raise ValueError(f"the demo builds its scene with Blender's bpy module, which is not importable "
                         f"here ({exc}); run 'bash tools/setup.sh' (it installs bpy 5.0.1 into .venv) "
                         f"and use .venv/bin/intercmdm") from None
    if not (REPO_ROOT / "addon" / "scene.py").is_file():
        raise ValueError(f"the demo needs the add-on's modules in {REPO_ROOT / 'addon'} (a checkout of the "
                         f"repository, installed with 'pip install -e .'); this copy of intercmdm_core has none")
    if str(REPO_ROOT) not in sys.path:
        sys.path.insert(0, str(REPO_ROOT))
    from addon import export, scene
    return scene, export


class _Console:
    """Progress bars on the real terminal while Blender's C-level chatter goes to a log file."""

    def __init__(self, log_path: Path | None):
        self.log_path = log_path
        self.stream = os.fdopen(os.dup(sys.stderr.fileno()), "w", buffering=1)

    @contextlib.contextmanager
    def quiet(self):
        if self.log_path is None:
            yield
            return
        sys.stdout.flush()
        sys.stderr.flush()
        saved = os.dup(1), os.dup(2)
        with open(self.log_path, "ab") as log:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            try:
                yield
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                try:
                    import ctypes
                    ctypes.CDLL(None).fflush(None)
                except (OSError, AttributeError):  # pragma: no cover - not glibc
                    pass
                os.dup2(saved[0], 1)
                os.dup2(saved[1], 2)
                os.close(saved[0])
                os.close(saved[1])

    def close(self):
        try:
            self.stream.close()
        except OSError:  # pragma: no cover
            pass


class _Phases:
    def __init__(self, console: _Console):
        self.console = console
        self.times: list = []

    @contextlib.contextmanager
    def phase(self, name: str, total: int, unit: str = "step"):
        from tqdm import tqdm
        bar = tqdm(total=total, desc=f"{name:8s}", unit=unit, file=self.console.stream,
                   dynamic_ncols=True, leave=True)
        t0 = time.perf_counter()
        try:
            yield bar
        finally:
            bar.close()
            self.times.append((name, time.perf_counter() - t0))


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timeline", default=None,
                   help="timeline JSON, or the name of a shipped one (default: presets/timelines/demo.json)")
    p.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    p.add_argument("--mask", choices=MASK_KINDS, default=None,
                   help="mask for segments that set none (default simultaneous)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-cleanup", action="store_true",
                   help="skip the physical clean-up pass (feet, floor, rigid limbs, no body inside the other)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the bundled demo)")
    g.add_argument("--tiny", action="store_true",
                   help="random weights of the tiny config instead of a checkpoint (tests; the motion is noise)")
    p.add_argument("--rig", choices=("mannequin", "rigify"), default="mannequin",
                   help="the characters: the bundled mannequins, or Rigify human metarigs")
    p.add_argument("--frames-only", action="store_true",
                   help="skip rendering: generate, build and save the scene, export npz and BVH")
    p.add_argument("--resolution", type=parse_resolution, default=DEFAULT_RESOLUTION,
                   help="render size WxH, or W for 16:9 (default 640x360)")
    p.add_argument("--render-frames", type=_positive_int, default=8,
                   help="frames on the contact sheet, spread over the take (default 8)")
    p.add_argument("--video", choices=("auto", "mp4", "gif", "none"), default="auto",
                   help="preview video: MP4 through Blender's FFMPEG (auto: when available), else GIF")
    p.add_argument("--verbose", action="store_true", help="show Blender's console output "
                   "(default: written to <out>/blender.log)")


@command("demo", "timeline -> motion -> Blender scene, preview render, npz and BVH (one command)")
def cmd_demo(argv):
    p = argparse.ArgumentParser(prog="intercmdm demo", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_args(p)
    a = p.parse_args(argv)
    t_start = time.perf_counter()

    # -- every input is checked before anything slow happens
    from ..pipeline import InterCMDMPipeline
    from ..timeline import load_timeline
    timeline_path = _resolve_timeline(a.timeline)
    timeline = load_timeline(timeline_path)
    sc, ex = _import_blender()
    if a.video == "mp4" and not sc.has_ffmpeg():
        raise ValueError("--video mp4: this Blender build has no FFMPEG video output; use --video gif")
    out = Path(a.out).expanduser()
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--out: cannot create {out} ({exc.strerror})") from None
    if a.tiny:
        from ..config import InterCMDMConfig
        pipe = InterCMDMPipeline.from_config(InterCMDMConfig.preset("tiny"), seed=0)
        source = "random tiny weights (--tiny)"
    else:
        try:
            pipe = InterCMDMPipeline.from_checkpoint(a.checkpoint)
        except ValueError as exc:
            hint = "" if a.checkpoint else " (or try the pipeline with random weights: --tiny)"
            raise ValueError(f"{'--checkpoint: ' if a.checkpoint else ''}{exc}{hint}") from None
        source = f"checkpoint {pipe.source}"
    W, H = a.resolution
    console = _Console(None if a.verbose else out / "blender.log")
    if console.log_path is not None and console.log_path.exists():
        console.log_path.unlink()
    phases = _Phases(console)
    n_frames_tl = sum(timeline.block_counts(pipe.block_frames)) * pipe.block_frames
    print(f"intercmdm demo: {timeline_path} ({len(timeline.segments)} segments, {n_frames_tl} frames, "
          f"{n_frames_tl / 30:.1f} s), {source}, rig {a.rig}, output {out}/", flush=True)
    written = []
    try:
        # 1. generate
        with phases.phase("generate", 1) as bar:
            def progress(done, total):
                bar.total = total
                bar.n = done
                bar.refresh()
            motion = pipe.generate(timeline, seed=a.seed, mask=a.mask, on_progress=progress,
                                   cleanup=False if a.no_cleanup else None)

        # 2. scene
        with phases.phase("scene", 6) as bar, console.quiet():
            sc.new_scene()
            bar.update(1)
            try:
                demo = sc.build_demo_scene(motion.joints, motion.boundaries, motion.captions, rig=a.rig,
                                           take="demo", start_frame=1, width=W, height=H,
                                           on_step=lambda _name: bar.update(1))
            except RuntimeError as exc:   # e.g. Rigify missing from this Blender
                raise ValueError(f"--rig {a.rig}: {exc}") from None
            sc.setup_workbench(demo.scene, W, H)

        # 3. save
        blend = out / "demo.blend"
        with phases.phase("save", 1) as bar, console.quiet():
            import bpy
            bpy.ops.wm.save_as_mainfile(filepath=str(blend.resolve()), check_existing=False)
            bar.update(1)
        written.append(blend)

        # 4. export
        with phases.phase("export", 3, unit="file") as bar, console.quiet():
            npz = out / "demo.npz"
            motion.save_npz(npz)
            bar.update(1)
            bvhs = []
            for i, arm in enumerate(demo.people):
                bvhs.append(ex.export_bvh(arm, out / f"person{i + 1}.bvh",
                                          frame_start=demo.frame_start, frame_end=demo.frame_end))
                bar.update(1)
        written += [npz, *bvhs]

        if not a.frames_only:
            # 5. sheet
            frames = sc.sheet_frames(demo.frame_start, demo.frame_end, a.render_frames)
            with phases.phase("sheet", len(frames) + 1, unit="frame") as bar, console.quiet():
                for old in (out / "frames").glob("frame_*.png"):
                    old.unlink()
                stills = sc.render_stills(demo.scene, frames, out / "frames",
                                          on_frame=lambda _p: bar.update(1))
                sheet = sc.save_rgba(compose_sheet([sc.load_rgba(q) for q in stills]), out / "sheet.png")
                bar.update(1)
            written += [sheet]

            # 6. video
            kind = a.video
            if kind == "auto":
                kind = "mp4" if sc.has_ffmpeg() else "gif"
            if kind == "mp4":
                n = len(range(demo.frame_start, demo.frame_end + 1, VIDEO_STEP))
                with phases.phase("video", n, unit="frame") as bar, console.quiet():
                    video = sc.render_video(demo.scene, out / "demo.mp4", frame_step=VIDEO_STEP,
                                            on_frame=lambda: bar.update(1))
                written.append(video)
            elif kind == "gif":
                gif_frames = list(range(demo.frame_start, demo.frame_end + 1, GIF_STEP))
                with phases.phase("gif", len(gif_frames) + 1, unit="frame") as bar, console.quiet():
                    tmp = out / "frames" / "gif"
                    for old in tmp.glob("*.png"):
                        old.unlink()
                    paths = sc.render_stills(demo.scene, gif_frames, tmp, antialiasing="FXAA",
                                            on_frame=lambda _p: bar.update(1))
                    imgs = [np.clip(np.round(sc.load_rgba(q)[..., :3] * 255), 0, 255).astype(np.uint8)
                            for q in paths]
                    video = out / "demo.gif"
                    video.write_bytes(encode_gif(imgs, fps=30.0 / GIF_STEP))
                    for q in paths:
                        q.unlink()
                    tmp.rmdir()
                    bar.update(1)
                written.append(video)
    finally:
        console.close()

    total = time.perf_counter() - t_start
    print(f"\n{motion.num_frames} frames ({motion.num_frames / motion.fps:.1f} s), segments at frames "
          f"{', '.join(str(1 + b) for b in motion.boundaries[:-1])}; wall time per phase:")
    for name, dt in phases.times:
        print(f"  {name:9s} {dt:7.1f} s")
    print(f"  {'total':9s} {total:7.1f} s (with start-up)")
    print("wrote:")
    for w in written:
        print(f"  {w}")
    if a.frames_only:
        print("  (no preview rendered: --frames-only)")
    return 0
