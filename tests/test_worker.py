"""The generation worker (intercmdm_core/worker.py) through its JSON-lines protocol (docs/WORKER.md),
driven by the add-on's own client (addon/worker_client.py, pure Python) with the tiny random model."""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def _load_client():
    spec = importlib.util.spec_from_file_location("_intercmdm_worker_client", REPO / "addon" / "worker_client.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


wc = _load_client()

SEG = [{"text": "walk, shake hands", "seconds": 0.8}, {"text": "synchronized walk", "seconds": 0.4,
                                                        "mask": "leader_follower", "delta": 4}]
LONG = [{"text": "alternating squats", "seconds": 120.0}]


def start(*args):
    c = wc.WorkerClient(sys.executable, args=["--tiny", "--threads", "1", *args]).start()
    ready = c.wait_for("ready", 60)
    assert ready["event"] == "ready", ready
    assert ready["protocol"] == 1 and ready["pid"] == c.pid
    return c


def run_job(c, req, timeout=120):
    """Send a request; collect events until its terminal event."""
    c.send(req)
    events = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ev = c.wait_event(deadline - time.monotonic())
        if ev is None:
            break
        events.append(ev)
        if ev["event"] in ("done", "error", "cancelled", "exit"):
            return events
    raise AssertionError(f"no terminal event; got {[e['event'] for e in events]}")


def gone(pid, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        # a zombie still answers kill(0); reaped processes do not
        try:
            if Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z":
                return True
        except OSError:
            return True
        time.sleep(0.05)
    return False


@pytest.fixture(scope="module")
def worker():
    c = start()
    yield c
    c.stop()
    assert not c.alive()


def test_ping_and_quit():
    c = start()
    c.send({"cmd": "ping", "id": 7})
    ev = c.wait_for("pong", 10)
    assert ev["id"] == 7 and ev["busy"] is False
    c.send({"cmd": "quit"})
    assert c.wait_for("bye", 10)["event"] == "bye"
    assert c.wait_for("exit", 10)["returncode"] == 0
    c.terminate()
    assert gone(c.pid)


def test_bad_requests_are_events_not_crashes(worker):
    c = worker
    c.proc.stdin.write("this is not json\n")
    c.proc.stdin.flush()
    ev = c.wait_for("error", 10)
    assert ev["code"] == "bad_request" and "JSON" in ev["message"]
    for req, code, word in [
        ({"cmd": "fly", "id": 1}, "bad_request", "unknown cmd"),
        ({"nocmd": True}, "bad_request", "cmd"),
        ({"cmd": "generate", "id": 2}, "bad_request", "timeline"),
        ({"cmd": "generate", "id": 3, "timeline": SEG, "stepz": 3}, "bad_request", "stepz"),
        ({"cmd": "generate", "id": 4, "timeline": {"segments": [{"text": " ", "seconds": 1}]}}, "bad_timeline", "caption"),
        ({"cmd": "generate", "id": 5, "timeline": {"segments": [{"text": "walk", "seconds": -1}]}}, "bad_timeline", "positive"),
        ({"cmd": "generate", "id": 6, "timeline": {"segments": []}}, "bad_timeline", "empty"),
        ({"cmd": "generate", "id": 61, "timeline": [{"text": "a", "text2": "", "seconds": 1}]}, "bad_timeline",
         "segment 1: 'text2'"),
        ({"cmd": "generate", "id": 62, "timeline": [{"text1": "squat", "seconds": 1}]}, "bad_timeline",
         "'text' is missing"),
        ({"cmd": "generate", "id": 7, "timeline": SEG, "steps": "many"}, "bad_request", "steps"),
        ({"cmd": "generate", "id": 71, "timeline": SEG, "precision": "int4"}, "bad_request", "precision"),
        ({"cmd": "generate", "id": 8, "timeline": SEG, "observed": [[1, 2]]}, "bad_request", "observed"),
        ({"cmd": "extend", "id": 9, "timeline": SEG}, "bad_request", "state"),
        ({"cmd": "extend", "id": 10, "timeline": SEG, "state": "bm90IGEgc3RhdGU="}, "bad_state", "state"),
        ({"cmd": "extend", "id": 11, "timeline": SEG, "state": "!!!"}, "bad_state", "base64"),
    ]:
        ev = run_job(c, req)[-1] if req.get("cmd") in ("generate", "extend") else (c.send(req) or c.wait_for("error", 10))
        assert ev["event"] == "error", (req, ev)
        assert ev["code"] == code, (req, ev)
        assert word.lower() in ev["message"].lower(), (req, ev)
        assert ev.get("id") == req.get("id")
    c.send({"cmd": "ping"})
    assert c.wait_for("pong", 10)["busy"] is False
    assert c.alive()


def test_bad_checkpoints(worker, tmp_path):
    ev = run_job(worker, {"cmd": "generate", "id": "m", "timeline": SEG,
                          "checkpoint": str(tmp_path / "nowhere")})[-1]
    assert ev["code"] == "bad_checkpoint" and "nowhere" in ev["message"]
    bad = tmp_path / "corrupt"
    bad.mkdir()
    (bad / "config.json").write_text("{not json")
    (bad / "model.safetensors").write_bytes(b"\x00garbage" * 10)
    ev = run_job(worker, {"cmd": "generate", "id": "c", "timeline": SEG, "checkpoint": str(bad)})[-1]
    assert ev["event"] == "error" and ev["code"] == "bad_checkpoint", ev
    assert "corrupt" in ev["message"]


def test_generate_streams_blocks_then_extend_continues(worker, tmp_path):
    out = tmp_path / "m.npz"
    events = run_job(worker, {"cmd": "generate", "id": "g", "timeline": SEG, "steps": 2, "seed": 3,
                              "out": str(out)})
    done = events[-1]
    assert done["event"] == "done", done
    blocks = [e for e in events if e["event"] == "block"]
    progress = [e for e in events if e["event"] == "progress"]
    assert done["frames"] == 36 and done["start_frame"] == 0
    assert done["boundaries"] == [0, 24, 36] and done["masks"] == ["simultaneous", "leader_follower"]
    # the clean-up pass holds back the last 4 frames of each block until the next one (or the end)
    assert [b["start_frame"] for b in blocks] == [0, 8, 20, 32] and [b["frames"] for b in blocks] == [8, 12, 12, 4]
    assert progress and progress[-1]["done"] == progress[-1]["total"]
    streamed = np.concatenate([np.asarray(b["joints"], np.float32) for b in blocks], axis=1)
    assert streamed.shape == (2, 36, 22, 3)
    with np.load(out) as d:
        np.testing.assert_allclose(streamed, d["joints"], atol=2e-5)
    # Extend from the state: one more segment; what one uninterrupted run gives, but for the seam (the
    # first call flushed its last 4 frames without look-ahead; the extension blends from them).
    ext = run_job(worker, {"cmd": "extend", "id": "e", "steps": 2, "seed": 3, "state": done["state"],
                           "timeline": [{"text": "walk", "seconds": 0.4}]})[-1]
    assert ext["event"] == "done", ext
    assert ext["start_frame"] == 36 and ext["frames"] == 12 and ext["boundaries"] == [0, 24, 36, 48]
    whole = run_job(worker, {"cmd": "generate", "id": "w", "steps": 2, "seed": 3,
                             "timeline": SEG + [{"text": "walk", "seconds": 0.4}], "out": str(tmp_path / "w.npz")})
    assert whole[-1]["event"] == "done"
    q = run_job(worker, {"cmd": "generate", "id": "q", "timeline": SEG, "steps": 2, "precision": "int8"})[-1]
    assert q["event"] == "done" and q["frames"] == 36, q
    ext_blocks = run_job(worker, {"cmd": "extend", "id": "e2", "steps": 2, "seed": 3, "state": done["state"],
                                  "timeline": [{"text": "walk", "seconds": 0.4}]})
    got = [e for e in ext_blocks if e["event"] == "block"]
    assert [b["start_frame"] for b in got] == [36, 44] and [b["frames"] for b in got] == [8, 4]
    got = np.concatenate([np.asarray(b["joints"], np.float32) for b in got], axis=1)
    with np.load(tmp_path / "w.npz") as d:
        np.testing.assert_allclose(got, d["joints"][:, 36:48], atol=0.05)
        np.testing.assert_allclose(streamed[:, :32], d["joints"][:, :32], atol=1e-4)


def test_reaction_mode_with_observed_file(worker, tmp_path):
    obs = np.zeros((30, 22, 3), np.float32)
    obs[:, :, 1] = np.linspace(0.0, 1.6, 22)[None]       # a column of joints standing upright
    obs[:, :, 2] = np.linspace(0, 0.5, 30)[:, None]       # walking forward
    np.save(tmp_path / "obs.npy", obs)
    events = run_job(worker, {"cmd": "generate", "id": "r", "steps": 2, "observed_path": str(tmp_path / "obs.npy"),
                              "observed_person": 1, "timeline": [{"text": "the other reacts", "seconds": 1.2}]})
    assert events[-1]["event"] == "done", events[-1]
    assert events[-1]["frames"] == 36 and events[-1]["masks"] == ["reactive"]


def test_cancel_mid_run_and_busy(worker):
    c = worker
    c.send({"cmd": "generate", "id": "long", "timeline": LONG, "steps": 30, "block_joints": False})
    ev = c.wait_for("block", 60)
    assert ev["id"] == "long"
    c.send({"cmd": "generate", "id": "second", "timeline": SEG})
    busy = c.wait_for("error", 10)
    assert busy["code"] == "busy" and busy["id"] == "second"
    c.send({"cmd": "ping", "id": "p"})
    assert c.wait_for("pong", 10)["busy"] is True
    c.send({"cmd": "cancel", "id": "x"})
    assert c.wait_for("cancelling", 10)["job"] == "long"
    ev = c.wait_for(["cancelled", "done", "error"], 60)
    assert ev["event"] == "cancelled" and ev["id"] == "long"
    c.send({"cmd": "cancel"})                      # a second cancel: harmless
    assert c.wait_for("idle", 10)["event"] == "idle"
    c.send({"cmd": "ping"})
    assert c.wait_for("pong", 10)["busy"] is False


def test_stdin_eof_ends_a_running_worker():
    c = start()
    c.send({"cmd": "generate", "id": "long", "timeline": LONG, "steps": 30, "block_joints": False})
    c.wait_for("block", 60)
    c.proc.stdin.close()                           # the parent went away
    ev = c.wait_for("exit", 30)
    assert ev["returncode"] == 0
    c.terminate()
    assert gone(c.pid)


def test_killed_worker_gives_exit_event():
    c = start()
    c.send({"cmd": "generate", "id": "long", "timeline": LONG, "steps": 30, "block_joints": False})
    c.wait_for("block", 60)
    c.kill()
    ev = c.wait_for("exit", 30)
    assert ev["returncode"] not in (0, None)
    c.terminate()
    assert gone(c.pid)


def test_missing_torch_is_an_error_event(tmp_path):
    """A Python without torch: the worker still answers ping, and generate says what is missing."""
    env_dir = tmp_path / "bare"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True, timeout=120)
    py = env_dir / ("Scripts/python.exe" if sys.platform == "win32" else "bin/python")
    res = subprocess.run([str(py), "-c", "import torch"], capture_output=True)
    if res.returncode == 0:
        pytest.skip("the bare venv sees torch")
    c = wc.WorkerClient(str(py)).start()
    assert c.wait_for("ready", 30)["event"] == "ready"
    c.send({"cmd": "ping"})
    assert c.wait_for("pong", 10)["event"] == "pong"
    ev = run_job(c, {"cmd": "generate", "id": 1, "timeline": SEG})[-1]
    assert ev["event"] == "error" and ev["code"] == "no_torch", ev
    assert "Install dependencies" in ev["message"]
    c.stop()
    assert gone(c.pid)


def test_protocol_doc_lists_every_event_and_code():
    doc = (REPO / "docs" / "WORKER.md").read_text()
    src = (REPO / "intercmdm_core" / "worker.py").read_text()
    for name in ("ready", "pong", "progress", "block", "done", "cancelling", "idle", "cancelled", "error", "bye"):
        assert f"`{name}`" in doc and f'"{name}"' in src, name
    for code in ("bad_request", "bad_timeline", "bad_checkpoint", "bad_state", "no_torch", "busy", "internal"):
        assert f"`{code}`" in doc and f'"{code}"' in src, code


def test_caption_per_person_through_the_protocol(worker):
    """text1/text2 pass the protocol into the take and its rollout state: done names each person's
    captions, and an extend from that state lists them too. (The tiny worker model's output head starts
    at zero, so what the captions do to the motion is tested on the pipeline, tests/test_pipeline.py.)"""
    seg = {"text1": "one person squats", "text2": "the other walks forward", "seconds": 0.4,
           "mask": "independent"}
    a = run_job(worker, {"cmd": "generate", "id": "p", "steps": 2, "seed": 1,
                         "timeline": [{"text": "stand", "seconds": 0.4}, seg]})[-1]
    assert a["event"] == "done", a
    assert a["captions"] == ["stand", "one person squats | the other walks forward"]
    assert a["captions1"] == ["stand", "one person squats"]
    assert a["captions2"] == ["stand", "the other walks forward"]
    b = run_job(worker, {"cmd": "extend", "id": "q", "steps": 2, "state": a["state"],
                         "timeline": [{"text": "stand", "text2": "the other waves", "seconds": 0.4}]})[-1]
    assert b["event"] == "done", b
    assert b["captions1"] == ["stand", "one person squats", "stand"]
    assert b["captions2"] == ["stand", "the other walks forward", "the other waves"]


def test_start_candidates_through_the_protocol(worker):
    """`start_candidates` reaches the pipeline: off (1), no choice is reported; on, `done` says which
    draw of the first block the take kept; a wrong type is a bad request."""
    req = {"cmd": "generate", "steps": 2, "seed": 1, "timeline": SEG[:1], "block_joints": False}
    off = run_job(worker, {**req, "id": "s1", "start_candidates": 1})[-1]
    assert off["event"] == "done" and "start_variant" not in off, off
    on = run_job(worker, {**req, "id": "s2", "start_candidates": 3})[-1]
    assert on["event"] == "done" and on["start_variant"] in (0, 1, 2), on
    bad = run_job(worker, {**req, "id": "s3", "start_candidates": "many"})[-1]
    assert bad["event"] == "error" and bad["code"] == "bad_request", bad
