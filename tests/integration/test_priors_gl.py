"""Priors of a generated sequence: files and socket give the same frames; accuracy bounds."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from eval.evaluate import evaluate
from perception.priors import FilePriors, GTPriors, PriorsComputer, compute_priors, sequence_frames
from perception.protocol import SocketPriors, serve
from sim.cli import main

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def priors_name(seq_dir):
    compute_priors(seq_dir, "flowstereo", seg_weights=None, progress=False)
    return "flowstereo"


def test_flow_and_stereo_accuracy_bounds(seq_dir, priors_name):
    r = evaluate(seq_dir, priors=priors_name)
    # measured on this sequence: EPE ~5 px (a 130 deg/s turn), Fl-all ~0.1, abs-rel ~0.025
    assert r["flow"]["epe_px"] < 10 and r["flow"]["fl_all"] < 0.2
    assert r["depth"]["abs_rel"] < 0.05 and r["depth"]["coverage"] > 0.7
    t = r["timing"]["priors_ms_per_frame"]
    assert set(t) == {"flow", "stereo"}


def test_file_and_socket_priors_agree(seq, priors_name):
    files = FilePriors(seq, priors_name)
    computer = PriorsComputer(seq.meta.K, seq.meta.baseline_m, seg_weights=None)
    ready = threading.Event()
    addr = {}

    def frames(start):
        for fp in sequence_frames(seq, computer):
            if fp.frame >= start:
                yield fp

    t = threading.Thread(target=serve, args=(frames, seq.n, (seq.meta.width, seq.meta.height), "127.0.0.1:0"),
                         kwargs={"max_clients": 1, "ready": lambda a: (addr.update(a=a), ready.set()),
                                 "accept_timeout": 20}, daemon=True)  # fmt: skip
    t.start()
    assert ready.wait(10)
    sock = SocketPriors(f"127.0.0.1:{addr['a'][1]}", timeout=30)
    assert sock.n == seq.n
    for i in range(seq.n):
        a, b = files.get(i), sock.get(i)
        assert a.t_ns == b.t_ns == seq.t_ns[i]
        if i < seq.n - 1:
            np.testing.assert_allclose(a.flow, b.flow, atol=1e-6)  # .flo is float32: exact
        else:
            assert a.flow is None and b.flow is None
        np.testing.assert_allclose(a.depth_m, b.depth_m, atol=0.006)  # files hold 1 cm steps
    sock.close()
    t.join(10)


def test_gt_priors_are_masks_and_flow_without_depth(seq):
    g = GTPriors(seq).get(0)
    np.testing.assert_array_equal(g.instance, seq.instance(0))
    np.testing.assert_array_equal(g.flow, seq.flow(0))
    assert g.depth_m is None
    cls = seq.meta.class_of
    assert all(d["class_id"] == cls[d["id"]] for d in g.detections)


def test_priors_cli_errors(seq_dir, capsys):
    assert main(["priors", "--seq", str(seq_dir), "--seg-weights", "missing.pt"]) == 2
    assert "train-seg" in capsys.readouterr().err
    assert main(["priors", "--seq", str(seq_dir), "--seg-weights", "none", "--name", "flowstereo"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["priors", "--seq", str(seq_dir), "--seg-weights", "none", "--serve", "nohost"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err


def test_priors_cli_stereo_settings(seq_dir, capsys):
    """`bfm priors --stereo-pad-left` computes SGM depth up to the left edge (priors.json records
    it, and the strip SGBM leaves out gets depth); a disparity range SGBM cannot take is refused."""
    import json

    assert main(["priors", "--seq", str(seq_dir), "--seg-weights", "none", "--stereo-disparities", "40"]) == 2
    assert "multiple of 16" in capsys.readouterr().err
    argv = ["priors", "--seq", str(seq_dir), "--seg-weights", "none", "--quiet", "--stereo-pad-left"]
    assert main([*argv, "--name", "padded"]) == 0
    stereo = json.loads((seq_dir / "priors" / "padded" / "priors.json").read_text())["settings"]["stereo"]
    assert stereo["pad_left"] is True and stereo["subpixel"] is not None
    from sim.format import Priors

    d = Priors(seq_dir, "padded").depth_m(1)
    assert (d[:, 40:96] > 0).mean() > 0.3  # no depth at all there unpadded (96 disparities)
