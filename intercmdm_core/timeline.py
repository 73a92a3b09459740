"""Caption timelines: a list of segments, each a caption and a duration, optionally its own mask.

JSON form (only `text` -- or both `text1` and `text2` -- and `seconds` are required):

    {"segments": [{"text": "two people greet each other", "seconds": 4.0,
                   "mask": "simultaneous", "delta": 12, "reactor": 2, "one_way": false}, ...]}

- `text1`, `text2`: person 1's and person 2's own captions (optional). A person without one uses
  `text`. `text` may be left out only when both `text1` and `text2` are given; the segment's one-line
  label (markers, `Motion.captions`) is then "text1 | text2". An empty or non-string caption is an
  error; `null` is the same as leaving the field out. With neither `text1` nor `text2` the segment is
  exactly the shared-caption segment of before (same numbers);
- `mask`: simultaneous | reactive | leader_follower | independent (default: the run's mask,
  itself simultaneous by default);
- `delta`: the leader-follower window in latent tokens (1 token = 4 frames = 0.133 s), default 12;
- `reactor`: 1 or 2, the person who reacts under the reactive mask (default 2);
- `one_way`: true selects Reactive* (the observed person never attends to the reactor).
Durations are rounded to whole 12-frame blocks (0.4 s), at least one block; a segment may last at
most `MAX_SECONDS`.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from .config import FPS
from .model.masks import MASK_KINDS, validate_mask_args

MAX_SECONDS = 600.0
MAX_SEGMENTS = 1000
DEFAULT_DELTA = 12
SEGMENT_FIELDS = ("text", "seconds", "mask", "delta", "reactor", "one_way", "text1", "text2")


class TimelineError(ValueError):
    """A malformed timeline; the message says which segment and field."""


def caption_label(text: str | None, text1: str | None = None, text2: str | None = None) -> str:
    """The one-line name of a segment: its shared caption, else "person 1's | person 2's"."""
    if text:
        return text
    return f"{text1 or ''} | {text2 or ''}"


@dataclass
class Segment:
    text: str | None            # the shared caption; None only when text1 and text2 are both given
    seconds: float
    mask: str | None = None
    delta: int | None = None
    reactor: int | None = None
    one_way: bool = False
    text1: str | None = None    # person 1's own caption (None: person 1 uses `text`)
    text2: str | None = None    # person 2's own caption (None: person 2 uses `text`)

    @property
    def captions(self) -> tuple[str | None, str | None]:
        """(person 1's caption, person 2's caption): each person's own, else the shared `text`."""
        return (self.text1 if self.text1 is not None else self.text,
                self.text2 if self.text2 is not None else self.text)

    @property
    def label(self) -> str:
        return caption_label(self.text, self.text1, self.text2)

    def resolved(self, mask: str | None = None, delta: int | None = None, reactor: int | None = None) -> "Segment":
        """This segment with the run's defaults filled in where it sets nothing."""
        kind = self.mask or mask or "simultaneous"
        d = self.delta if self.delta is not None else delta
        if kind == "leader_follower" and d is None:
            d = DEFAULT_DELTA
        r = self.reactor if self.reactor is not None else (reactor if reactor is not None else 2)
        validate_mask_args(kind, delta=d if kind == "leader_follower" else None, reactor=r)
        return replace(self, mask=kind, delta=d if kind == "leader_follower" else None, reactor=r)

    def num_blocks(self, block_frames: int) -> int:
        return max(1, int(round(self.seconds * FPS / block_frames)))


@dataclass
class Timeline:
    segments: list[Segment] = field(default_factory=list)

    def to_dict(self) -> dict:
        out = []
        for s in self.segments:
            d = {k: v for k, v in asdict(s).items() if v is not None}
            if not d.get("one_way"):
                d.pop("one_way", None)
            out.append(d)
        return {"segments": out}

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    def block_counts(self, block_frames: int) -> list[int]:
        return [s.num_blocks(block_frames) for s in self.segments]


def _segment(i: int, raw) -> Segment:
    where = f"segment {i + 1}"
    if not isinstance(raw, dict):
        raise TimelineError(f"{where}: expected an object with 'text' and 'seconds', got {type(raw).__name__}")
    unknown = set(raw) - set(SEGMENT_FIELDS)
    if unknown:
        raise TimelineError(f"{where}: unknown field(s) {sorted(unknown)}")
    own = {}
    for p, key in ((1, "text1"), (2, "text2")):
        value = raw.get(key)
        if value is not None and not isinstance(value, str):
            raise TimelineError(f"{where}: '{key}' (person {p}'s caption) must be a string, "
                                f"got {type(value).__name__}")
        if value is not None and not value.strip():
            raise TimelineError(f"{where}: '{key}' (person {p}'s caption) is empty; write one, or leave "
                                f"'{key}' out so that person {p} uses 'text'")
        own[key] = value.strip() if value is not None else None
    text = raw.get("text")
    if text is None:
        if own["text1"] is None or own["text2"] is None:
            who = " and ".join(f"person {p}" for p, k in ((1, "text1"), (2, "text2")) if own[k] is None)
            raise TimelineError(f"{where}: 'text' is missing; give the shared caption 'text' ({who} has no "
                                f"caption of its own), or both 'text1' and 'text2'")
    elif not isinstance(text, str) or not text.strip():
        raise TimelineError(f"{where}: 'text' must be a non-empty caption")
    seconds = raw.get("seconds")
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
        raise TimelineError(f"{where}: 'seconds' must be a number, got {seconds!r}")
    if seconds <= 0:
        raise TimelineError(f"{where}: 'seconds' must be positive, got {seconds}")
    if seconds > MAX_SECONDS:
        raise TimelineError(f"{where}: 'seconds' = {seconds} is absurd; at most {MAX_SECONDS:g} s per segment")
    mask = raw.get("mask")
    if mask is not None and mask not in MASK_KINDS:
        raise TimelineError(f"{where}: unknown mask {mask!r}; choose one of {', '.join(MASK_KINDS)}")
    delta = raw.get("delta")
    if delta is not None and (isinstance(delta, bool) or not isinstance(delta, int) or delta < 1):
        raise TimelineError(f"{where}: 'delta' must be an integer >= 1 (latent tokens), got {delta!r}")
    reactor = raw.get("reactor")
    if reactor is not None and (isinstance(reactor, bool) or reactor not in (1, 2)):
        raise TimelineError(f"{where}: 'reactor' must be 1 or 2, got {reactor!r}")
    one_way = raw.get("one_way", False)
    if not isinstance(one_way, bool):
        raise TimelineError(f"{where}: 'one_way' must be true or false")
    return Segment(text.strip() if text is not None else None, float(seconds), mask, delta, reactor, one_way,
                   own["text1"], own["text2"])


def parse_timeline(data) -> Timeline:
    """Validate a decoded JSON object (or a list of segments) and build a Timeline."""
    if isinstance(data, dict):
        if "segments" not in data:
            raise TimelineError("timeline: missing 'segments' (expected {\"segments\": [...]})")
        segs = data["segments"]
    else:
        segs = data
    if not isinstance(segs, list):
        raise TimelineError("timeline: 'segments' must be a list")
    if not segs:
        raise TimelineError("timeline: the segment list is empty; add at least one caption")
    if len(segs) > MAX_SEGMENTS:
        raise TimelineError(f"timeline: {len(segs)} segments; at most {MAX_SEGMENTS}")
    return Timeline([_segment(i, s) for i, s in enumerate(segs)])


def loads_timeline(text: str, source: str = "timeline") -> Timeline:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TimelineError(f"{source}: invalid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    return parse_timeline(data)


def load_timeline(path: str | Path) -> Timeline:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise TimelineError(f"{p}: cannot read the timeline ({exc.strerror})") from None
    try:
        return loads_timeline(text, str(p))
    except TimelineError as exc:
        msg = str(exc)
        raise TimelineError(msg if msg.startswith(str(p)) else f"{p}: {msg}") from None
