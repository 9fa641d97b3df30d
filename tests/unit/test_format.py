"""Unit tests of sim/format.py: every writer round-trips through its reader, and every reader
refuses malformed input with a FormatError that names the file. All inputs are made here."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from sim import format as fmt
from sim.format import FormatError
from sim.geometry import make_T, quat_to_rot

RNG_SEED = 1234


def _rng() -> np.random.Generator:
    return np.random.default_rng(RNG_SEED)


def _random_poses(rng: np.random.Generator, n: int, scale: float = 50.0) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    t = rng.uniform(-scale, scale, size=(n, 3))
    return make_T(quat_to_rot(q), t)


# =========================================================================== PNG
class TestPng:
    def test_rgb_uint8_round_trip_exact(self, tmp_path: Path):
        img = _rng().integers(0, 256, size=(6, 8, 3), dtype=np.uint8)
        p = tmp_path / "sub" / "rgb.png"  # parent folder is created by the writer
        fmt.write_png(p, img)
        back = fmt.read_png(p, np.uint8, 3)
        assert back.dtype == np.uint8
        assert back.shape == (6, 8, 3)
        np.testing.assert_array_equal(back, img)

    def test_a_camera_image_decodes_to_opencvs_pixels(self, tmp_path: Path):
        """rgb uint8 asked for as such is decoded by libspng; the pixels are OpenCV's (colour
        swapped), at each compression level; garbage asked for so is a FormatError all the same."""
        img = _rng().integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
        img[:20] = img[0, 0]  # flat rows too, which the PNG filters treat otherwise
        for level in (0, 3, 9):
            p = tmp_path / f"cam{level}.png"
            fmt.write_png(p, img, compression=level)
            via_cv2 = cv2.cvtColor(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGR2RGB)
            np.testing.assert_array_equal(fmt.read_png(p, np.uint8, 3), via_cv2)
            np.testing.assert_array_equal(via_cv2, img)
        bad = tmp_path / "bad.png"
        bad.write_bytes(b"\x89PNG\r\n\x1a\n but then nothing")
        with pytest.raises(FormatError, match="bad.png"):
            fmt.read_png(bad, np.uint8, 3)

    def test_rgb_channel_order_preserved(self, tmp_path: Path):
        img = np.zeros((4, 5, 3), np.uint8)
        img[..., 0] = 255  # pure red
        img[0, 0] = (1, 2, 3)
        p = tmp_path / "red.png"
        fmt.write_png(p, img)
        back = fmt.read_png(p)
        assert tuple(back[1, 1]) == (255, 0, 0)
        assert tuple(back[0, 0]) == (1, 2, 3)

    @pytest.mark.parametrize("compression", [0, 1, 9])
    def test_compression_levels_lossless(self, tmp_path: Path, compression: int):
        img = _rng().integers(0, 256, size=(6, 8, 3), dtype=np.uint8)
        p = tmp_path / "c.png"
        fmt.write_png(p, img, compression=compression)
        np.testing.assert_array_equal(fmt.read_png(p), img)

    def test_gray_uint8_round_trip_exact(self, tmp_path: Path):
        img = _rng().integers(0, 256, size=(6, 8), dtype=np.uint8)
        p = tmp_path / "g8.png"
        fmt.write_png(p, img)
        back = fmt.read_png(p, np.uint8, 1)
        assert back.dtype == np.uint8 and back.shape == (6, 8)
        np.testing.assert_array_equal(back, img)

    def test_gray_uint16_round_trip_exact(self, tmp_path: Path):
        img = _rng().integers(0, 65536, size=(6, 8), dtype=np.uint16)
        img[0, 0], img[0, 1] = 0, 65535  # extremes
        p = tmp_path / "g16.png"
        fmt.write_png(p, img)
        back = fmt.read_png(p, np.uint16, 1)
        assert back.dtype == np.uint16 and back.shape == (6, 8)
        np.testing.assert_array_equal(back, img)

    def test_non_contiguous_input(self, tmp_path: Path):
        big = _rng().integers(0, 256, size=(12, 16, 3), dtype=np.uint8)
        img = big[::2, ::2]
        p = tmp_path / "nc.png"
        fmt.write_png(p, img)
        np.testing.assert_array_equal(fmt.read_png(p), img)

    @pytest.mark.parametrize(
        "bad",
        [
            np.zeros((4, 4, 3), np.uint16),  # colour must be uint8
            np.zeros((4, 4, 4), np.uint8),  # colour must have 3 channels
            np.zeros((4, 4), np.float32),  # single-channel must be uint8/uint16
            np.zeros((4, 4), np.int32),
        ],
    )
    def test_write_refuses_bad_arrays(self, tmp_path: Path, bad: np.ndarray):
        p = tmp_path / "bad.png"
        with pytest.raises(ValueError, match="bad.png"):
            fmt.write_png(p, bad)

    def test_read_missing_file(self, tmp_path: Path):
        p = tmp_path / "nope.png"
        with pytest.raises(FormatError, match="nope.png") as e:
            fmt.read_png(p)
        assert str(p) in str(e.value)

    def test_read_not_a_png(self, tmp_path: Path):
        p = tmp_path / "garbage.png"
        p.write_bytes(b"this is not a png at all")
        with pytest.raises(FormatError) as e:
            fmt.read_png(p)
        assert str(p) in str(e.value)

    def test_read_wrong_dtype(self, tmp_path: Path):
        p = tmp_path / "g8.png"
        fmt.write_png(p, np.zeros((4, 4), np.uint8))
        with pytest.raises(FormatError, match="uint16") as e:
            fmt.read_png(p, np.uint16)
        assert str(p) in str(e.value)

    def test_read_wrong_channels(self, tmp_path: Path):
        p = tmp_path / "rgb.png"
        fmt.write_png(p, np.zeros((4, 4, 3), np.uint8))
        with pytest.raises(FormatError, match="channel") as e:
            fmt.read_png(p, np.uint8, 1)
        assert str(p) in str(e.value)
        g = tmp_path / "g.png"
        fmt.write_png(g, np.zeros((4, 4), np.uint8))
        with pytest.raises(FormatError, match="channel"):
            fmt.read_png(g, np.uint8, 3)


# =========================================================================== depth
class TestDepth:
    def test_invalid_values_encode_to_zero(self):
        d = np.array([np.inf, -np.inf, np.nan, 0.0, -1.0, -1e-9, 300.0001, 1e6])
        q = fmt.encode_depth(d, max_range_m=300.0)
        assert q.dtype == np.uint16
        np.testing.assert_array_equal(q, 0)
        np.testing.assert_array_equal(fmt.decode_depth(q), 0.0)

    def test_max_range_is_inclusive(self):
        q = fmt.encode_depth(np.array([300.0]), max_range_m=300.0)
        assert q[0] == 30000

    def test_quantisation_error_half_centimetre(self):
        rng = _rng()
        d = rng.uniform(0.005, 300.0, size=(60, 80))
        q = fmt.encode_depth(d, max_range_m=300.0)
        assert q.shape == d.shape and q.dtype == np.uint16
        assert np.all(q > 0)
        back = fmt.decode_depth(q)
        assert back.dtype == np.float32
        assert np.max(np.abs(back.astype(np.float64) - d)) <= 0.005 + 1e-5

    def test_exact_centimetres_round_trip(self):
        d = np.arange(1, 30001, dtype=np.float64) * 0.01
        q = fmt.encode_depth(d, max_range_m=300.0)
        np.testing.assert_array_equal(q, np.arange(1, 30001))
        np.testing.assert_allclose(fmt.decode_depth(q), d, atol=1e-4)

    def test_tiny_positive_depth_stays_a_surface(self):
        # rounding would give 0 (= no surface); the encoder keeps it at the smallest step
        q = fmt.encode_depth(np.array([0.001]), max_range_m=10.0)
        assert q[0] == 1

    def test_mixed_image_and_custom_scale(self, tmp_path: Path):
        d = np.array([[1.0, np.nan], [0.0, 2.5]])
        q = fmt.encode_depth(d, max_range_m=2.0, scale_m=0.001)
        np.testing.assert_array_equal(q, [[1000, 0], [0, 0]])
        p = tmp_path / "depth.png"
        fmt.write_png(p, q)
        back = fmt.decode_depth(fmt.read_png(p, np.uint16, 1), scale_m=0.001)
        np.testing.assert_allclose(back, [[1.0, 0.0], [0.0, 0.0]], atol=1e-6)


# =========================================================================== .flo
class TestFlo:
    def test_round_trip_exact(self, tmp_path: Path):
        flow = _rng().normal(scale=20.0, size=(6, 8, 2)).astype(np.float32)
        flow[0, 0] = (np.inf, -0.0)
        p = tmp_path / "flow" / "000000.flo"
        fmt.write_flo(p, flow)
        back = fmt.read_flo(p)
        assert back.dtype == np.float32 and back.shape == (6, 8, 2)
        np.testing.assert_array_equal(back, flow)
        assert back.flags.writeable

    def test_file_layout_is_middlebury(self, tmp_path: Path):
        flow = np.arange(6 * 8 * 2, dtype=np.float32).reshape(6, 8, 2)
        p = tmp_path / "f.flo"
        fmt.write_flo(p, flow)
        data = p.read_bytes()
        assert len(data) == 12 + 6 * 8 * 2 * 4
        assert np.frombuffer(data[:4], "<f4")[0] == np.float32(202021.25)
        assert data[:4] == b"PIEH"
        assert tuple(np.frombuffer(data[4:12], "<i4")) == (8, 6)  # width, then height
        np.testing.assert_array_equal(np.frombuffer(data[12:], "<f4"), flow.ravel())

    def test_float64_input_is_stored_as_float32(self, tmp_path: Path):
        flow = np.full((2, 3, 2), 0.1, np.float64)
        p = tmp_path / "f.flo"
        fmt.write_flo(p, flow)
        np.testing.assert_array_equal(fmt.read_flo(p), flow.astype(np.float32))

    @pytest.mark.parametrize("shape", [(4, 4), (4, 4, 3), (4, 4, 2, 1)])
    def test_write_refuses_bad_shape(self, tmp_path: Path, shape):
        with pytest.raises(ValueError):
            fmt.write_flo(tmp_path / "f.flo", np.zeros(shape, np.float32))

    def _good(self, tmp_path: Path) -> tuple[Path, bytes]:
        p = tmp_path / "good.flo"
        fmt.write_flo(p, np.ones((3, 4, 2), np.float32))
        return p, p.read_bytes()

    def test_wrong_magic(self, tmp_path: Path):
        _, data = self._good(tmp_path)
        p = tmp_path / "magic.flo"
        p.write_bytes(np.array([1.0], np.float32).tobytes() + data[4:])
        with pytest.raises(FormatError, match="magic") as e:
            fmt.read_flo(p)
        assert str(p) in str(e.value)

    @pytest.mark.parametrize("n", [0, 3, 4, 11])
    def test_truncated_header(self, tmp_path: Path, n: int):
        _, data = self._good(tmp_path)
        p = tmp_path / "short.flo"
        p.write_bytes(data[:n])
        with pytest.raises(FormatError, match="truncated") as e:
            fmt.read_flo(p)
        assert str(p) in str(e.value)

    @pytest.mark.parametrize("delta", [-4, -1, 1, 8])
    def test_wrong_byte_count(self, tmp_path: Path, delta: int):
        _, data = self._good(tmp_path)
        p = tmp_path / "count.flo"
        p.write_bytes(data[:delta] if delta < 0 else data + b"\0" * delta)
        with pytest.raises(FormatError, match="bytes") as e:
            fmt.read_flo(p)
        assert str(p) in str(e.value)

    @pytest.mark.parametrize("wh", [(0, 3), (4, -1), (200_000, 2)])
    def test_implausible_size(self, tmp_path: Path, wh):
        p = tmp_path / "size.flo"
        p.write_bytes(np.array([fmt.FLO_MAGIC], np.float32).tobytes() + np.array(wh, np.int32).tobytes())
        with pytest.raises(FormatError, match="size") as e:
            fmt.read_flo(p)
        assert str(p) in str(e.value)

    def test_missing_file(self, tmp_path: Path):
        p = tmp_path / "missing" / "000003.flo"
        with pytest.raises(FormatError, match="missing") as e:
            fmt.read_flo(p)
        assert str(p) in str(e.value)

    def test_accepts_str_path(self, tmp_path: Path):
        p, _ = self._good(tmp_path)
        assert fmt.read_flo(str(p)).shape == (3, 4, 2)


# =========================================================================== TUM
class TestTum:
    def test_round_trip(self, tmp_path: Path):
        rng = _rng()
        n = 25
        t_ns = np.cumsum(rng.integers(1, 10**9, size=n)).astype(np.int64) + 1_700_000_000_123_456_789
        t_ns[0] = 0
        t_ns = np.sort(t_ns)
        T = _random_poses(rng, n)
        p = tmp_path / "gt" / "cam0.tum"
        fmt.write_tum(p, t_ns, T)
        t_back, T_back = fmt.read_tum(p)
        assert t_back.dtype == np.int64
        np.testing.assert_array_equal(t_back, t_ns)
        assert T_back.shape == (n, 4, 4)
        np.testing.assert_allclose(T_back, T, atol=1e-8, rtol=0)

    def test_line_format(self, tmp_path: Path):
        p = tmp_path / "one.tum"
        fmt.write_tum(p, np.array([1_500_000_001]), make_T(np.eye(3), [1.0, 2.0, 3.0])[None])
        parts = p.read_text().split()
        assert len(parts) == 8
        assert parts[0] == "1.500000001"
        assert [float(x) for x in parts[1:]] == [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0]  # ... qx qy qz qw

    def test_hand_written_file_with_comments_and_blank_lines(self, tmp_path: Path):
        p = tmp_path / "hand.tum"
        p.write_text(
            "# timestamp tx ty tz qx qy qz qw\n"
            "\n"
            "0.5 1 2 3 0 0 0 1\n"
            "   \n"
            "  # indented comment\n"
            "1.25 0 0 0 0 0 1 0\n"  # 180 deg about z
            "2 0 0 0 0 0 0 2\n"  # non-unit quaternion is normalised
        )
        t, T = fmt.read_tum(p)
        np.testing.assert_array_equal(t, [500_000_000, 1_250_000_000, 2_000_000_000])
        np.testing.assert_allclose(T[0], make_T(np.eye(3), [1, 2, 3]), atol=1e-12)
        np.testing.assert_allclose(T[1][:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
        np.testing.assert_allclose(T[2], np.eye(4), atol=1e-12)

    @pytest.mark.parametrize(
        "line, match",
        [
            ("0.0 1 2 3 0 0 1", "7 columns"),
            ("0.0 1 2 3 0 0 0 1 5", "9 columns"),
            ("0.0 1 two 3 0 0 0 1", None),
            ("abc 1 2 3 0 0 0 1", None),
            ("0.0 0 0 0 0 0 0 0", "zero quaternion"),
            ("0.0 nan 0 0 0 0 0 1", "non-finite"),
            ("0.0 0 0 0 0 0 0 inf", "non-finite"),
        ],
    )
    def test_malformed_line(self, tmp_path: Path, line: str, match: str | None):
        p = tmp_path / "bad.tum"
        p.write_text("# header\n0.0 0 0 0 0 0 0 1\n" + line + "\n")
        with pytest.raises(FormatError, match=match) as e:
            fmt.read_tum(p)
        assert f"{p}:3" in str(e.value)  # file and line number

    @pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n"])
    def test_empty_file(self, tmp_path: Path, text: str):
        p = tmp_path / "empty.tum"
        p.write_text(text)
        with pytest.raises(FormatError, match="no poses") as e:
            fmt.read_tum(p)
        assert str(p) in str(e.value)

    def test_missing_file(self, tmp_path: Path):
        p = tmp_path / "none.tum"
        with pytest.raises(FormatError, match="missing") as e:
            fmt.read_tum(p)
        assert str(p) in str(e.value)

    @pytest.mark.parametrize(
        "text, ns",
        [
            ("12", 12_000_000_000),
            ("12.000000001", 12_000_000_001),
            ("0.1", 100_000_000),
            ("1.5e0", 1_500_000_000),
        ],
    )
    def test_time_parsing(self, tmp_path: Path, text: str, ns: int):
        p = tmp_path / "t.tum"
        p.write_text(f"{text} 0 0 0 0 0 0 1\n")
        t, _ = fmt.read_tum(p)
        assert int(t[0]) == ns


# =========================================================================== CSV
COLS = ["t_ns", "a", "b"]


class TestCsv:
    def test_round_trip(self, tmp_path: Path):
        rows = [[0, 0.5, -1.25], [10, 1e-9, 3.0], [20, 123456.789, 0.0]]
        p = tmp_path / "sub" / "x.csv"
        fmt.write_csv(p, COLS, rows)
        assert p.read_text().splitlines()[0] == "t_ns,a,b"
        d = fmt.read_csv(p, COLS, {"t_ns"})
        assert set(d) == set(COLS)
        assert d["t_ns"].dtype == np.int64 and d["a"].dtype == np.float64
        np.testing.assert_array_equal(d["t_ns"], [0, 10, 20])
        np.testing.assert_array_equal(d["a"], [0.5, 1e-9, 123456.789])
        np.testing.assert_array_equal(d["b"], [-1.25, 3.0, 0.0])

    def test_imu_columns_round_trip(self, tmp_path: Path):
        rng = _rng()
        vals = rng.normal(size=(5, 6))
        rows = [[i * 5_000_000, *map(float, v)] for i, v in enumerate(vals)]
        p = tmp_path / "imu.csv"
        fmt.write_csv(p, fmt.IMU_COLUMNS, rows)
        d = fmt.read_csv(p, fmt.IMU_COLUMNS, {"t_ns"})
        np.testing.assert_array_equal(np.stack([d[c] for c in fmt.IMU_COLUMNS[1:]], -1), vals)

    def test_header_only_gives_empty_columns(self, tmp_path: Path):
        p = tmp_path / "h.csv"
        fmt.write_csv(p, COLS, [])
        d = fmt.read_csv(p, COLS, {"t_ns"})
        assert all(len(v) == 0 for v in d.values())

    def test_blank_lines_skipped(self, tmp_path: Path):
        p = tmp_path / "b.csv"
        p.write_text("t_ns,a,b\n1,2,3\n\n4,5,6\n\n")
        d = fmt.read_csv(p, COLS, {"t_ns"})
        np.testing.assert_array_equal(d["t_ns"], [1, 4])

    @pytest.mark.parametrize("header", ["t_ns,a", "t_ns,b,a", "t,a,b", "t_ns;a;b", "t_ns,a,b,c"])
    def test_wrong_header(self, tmp_path: Path, header: str):
        p = tmp_path / "h.csv"
        p.write_text(header + "\n1,2,3\n")
        with pytest.raises(FormatError, match="header") as e:
            fmt.read_csv(p, COLS, {"t_ns"})
        assert str(p) in str(e.value)
        assert "t_ns,a,b" in str(e.value)  # the expected header

    def test_empty_file(self, tmp_path: Path):
        p = tmp_path / "e.csv"
        p.write_text("")
        with pytest.raises(FormatError, match="empty") as e:
            fmt.read_csv(p, COLS)
        assert str(p) in str(e.value)

    @pytest.mark.parametrize("bad_line", ["7,8", "7,8,9,10", "7"])
    def test_wrong_field_count_names_line(self, tmp_path: Path, bad_line: str):
        p = tmp_path / "n.csv"
        p.write_text("t_ns,a,b\n1,2,3\n4,5,6\n" + bad_line + "\n")
        with pytest.raises(FormatError, match="fields") as e:
            fmt.read_csv(p, COLS, {"t_ns"})
        assert f"{p}:4:" in str(e.value)

    @pytest.mark.parametrize(
        "row, column",
        [("1,x,3", "a"), ("1,2,", "b"), ("1.5,2,3", "t_ns"), ("one,2,3", "t_ns")],
    )
    def test_non_numeric(self, tmp_path: Path, row: str, column: str):
        p = tmp_path / "nn.csv"
        p.write_text("t_ns,a,b\n" + row + "\n")
        with pytest.raises(FormatError, match=f"column {column}") as e:
            fmt.read_csv(p, COLS, {"t_ns"})
        assert str(p) in str(e.value)

    @pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
    def test_non_finite(self, tmp_path: Path, value: str):
        p = tmp_path / "nf.csv"
        p.write_text(f"t_ns,a,b\n1,{value},3\n")
        with pytest.raises(FormatError, match="non-finite"):
            fmt.read_csv(p, COLS, {"t_ns"})

    def test_missing_file(self, tmp_path: Path):
        p = tmp_path / "absent.csv"
        with pytest.raises(FormatError, match="missing") as e:
            fmt.read_csv(p, COLS)
        assert str(p) in str(e.value)


class TestFramesCsv:
    def _write(self, tmp_path: Path, rows) -> Path:
        p = tmp_path / "frames.csv"
        fmt.write_csv(p, ["frame", "t_ns"], rows)
        return p

    def test_good(self, tmp_path: Path):
        p = self._write(tmp_path, [[0, 0], [1, 100_000_000], [2, 200_000_000]])
        t = fmt.read_frames_csv(p)
        assert t.dtype == np.int64
        np.testing.assert_array_equal(t, [0, 100_000_000, 200_000_000])

    @pytest.mark.parametrize("times", [[0, 100, 100], [0, 100, 50], [5, 4, 3]])
    def test_non_increasing_times(self, tmp_path: Path, times):
        p = self._write(tmp_path, [[i, t] for i, t in enumerate(times)])
        with pytest.raises(FormatError, match="increase") as e:
            fmt.read_frames_csv(p)
        assert str(p) in str(e.value)

    @pytest.mark.parametrize("frames", [[1, 2, 3], [0, 2, 3], [0, 1, 1], [1, 0, 2]])
    def test_wrong_frame_column(self, tmp_path: Path, frames):
        p = self._write(tmp_path, [[f, 10 * i] for i, f in enumerate(frames)])
        with pytest.raises(FormatError, match="frame column") as e:
            fmt.read_frames_csv(p)
        assert str(p) in str(e.value)

    def test_no_frames(self, tmp_path: Path):
        p = self._write(tmp_path, [])
        with pytest.raises(FormatError, match="no frames"):
            fmt.read_frames_csv(p)

    def test_wrong_header(self, tmp_path: Path):
        p = tmp_path / "frames.csv"
        p.write_text("index,t_ns\n0,0\n")
        with pytest.raises(FormatError, match="header"):
            fmt.read_frames_csv(p)


# =========================================================================== JSON
class TestJson:
    def test_deterministic_regardless_of_insertion_order(self):
        a = {"b": 1, "a": {"y": [1, 2], "x": "s"}, "c": None}
        b = {"c": None, "a": {"x": "s", "y": [1, 2]}, "b": 1}
        assert list(a) != list(b)
        assert fmt.dumps_json(a) == fmt.dumps_json(b)
        text = fmt.dumps_json(a)
        assert text.endswith("\n")
        assert text.index('"a"') < text.index('"b"') < text.index('"c"')
        assert json.loads(text) == a

    def test_numpy_scalars_and_arrays(self):
        obj = {
            "i64": np.int64(7),
            "i32": np.int32(-3),
            "u16": np.uint16(65535),
            "f32": np.float32(1.5),
            "f64": np.float64(0.25),
            "K": np.eye(3),
            "ids": np.arange(3, dtype=np.int64),
            "nested": [{"v": np.float32(2.0)}],
        }
        back = json.loads(fmt.dumps_json(obj))
        assert back == {
            "i64": 7,
            "i32": -3,
            "u16": 65535,
            "f32": 1.5,
            "f64": 0.25,
            "K": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            "ids": [0, 1, 2],
            "nested": [{"v": 2.0}],
        }
        assert isinstance(back["i64"], int) and isinstance(back["ids"][0], int)
        assert fmt.dumps_json(obj) == fmt.dumps_json(dict(reversed(list(obj.items()))))

    def test_numpy_bool_scalar(self):
        assert json.loads(fmt.dumps_json({"camouflaged": np.bool_(True)})) == {"camouflaged": True}

    def test_unserialisable_raises_type_error(self):
        with pytest.raises(TypeError, match="not JSON serialisable"):
            fmt.dumps_json({"x": object()})

    def test_read_json(self, tmp_path: Path):
        p = tmp_path / "x.json"
        p.write_text(fmt.dumps_json({"a": np.arange(2)}))
        assert fmt.read_json(p) == {"a": [0, 1]}

    def test_read_json_invalid(self, tmp_path: Path):
        p = tmp_path / "bad.json"
        p.write_text("{not json")
        with pytest.raises(FormatError, match="invalid JSON") as e:
            fmt.read_json(p)
        assert str(p) in str(e.value)

    def test_read_json_missing(self, tmp_path: Path):
        p = tmp_path / "none.json"
        with pytest.raises(FormatError, match="missing") as e:
            fmt.read_json(p)
        assert str(p) in str(e.value)


# =========================================================================== meta.json
W, H, N = 8, 6, 3


def _meta_dict(width: int = W, height: int = H) -> dict:
    K = np.array([[5.0, 0.0, (width - 1) / 2], [0.0, 5.0, (height - 1) / 2], [0.0, 0.0, 1.0]])
    T_bc = make_T(np.eye(3), [1.2, 0.0, 1.6])
    return {
        "schema_version": fmt.SCHEMA_VERSION,
        "scenario": {"name": "unit-test"},
        "seed": 0,
        "image_size": [width, height],
        "camera_hz": 10.0,
        "K": K,
        "baseline_m": 0.4,
        "T_body_cam0": T_bc,
        "T_body_imu": np.eye(4),
        "imu_hz": 200.0,
        "imu_noise": {"gyro_noise_density": 1.7e-4},
        "depth_scale_m": fmt.DEPTH_SCALE_M,
        "classes": {str(k): v for k, v in fmt.CLASSES.items()},
        "instances": [
            {"id": 1, "class_id": 2, "name": "tank_0", "camouflaged": False},
            {"id": 2, "class_id": 4, "name": "hel_0", "camouflaged": False},
        ],
    }


def _write_meta(path: Path, meta: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(fmt.dumps_json(meta))
    return path


class TestMeta:
    def test_parse_good(self, tmp_path: Path):
        m = fmt.parse_meta(_write_meta(tmp_path / "meta.json", _meta_dict()))
        assert (m.width, m.height) == (W, H)
        assert m.K.shape == (3, 3) and m.T_body_cam0.shape == (4, 4) and m.T_body_imu.shape == (4, 4)
        np.testing.assert_array_equal(m.T_body_cam0[:3, 3], [1.2, 0.0, 1.6])
        assert m.camera_hz == 10.0 and m.imu_hz == 200.0 and m.baseline_m == 0.4
        assert m.depth_scale_m == fmt.DEPTH_SCALE_M
        assert m.class_of == {1: 2, 2: 4}
        assert m.raw["scenario"] == {"name": "unit-test"}

    @pytest.mark.parametrize("version", [0, 2, "1", None])
    def test_wrong_schema_version(self, tmp_path: Path, version):
        meta = _meta_dict()
        meta["schema_version"] = version
        p = _write_meta(tmp_path / "meta.json", meta)
        with pytest.raises(FormatError, match="schema_version") as e:
            fmt.parse_meta(p)
        assert str(p) in str(e.value)

    def test_missing_schema_version(self, tmp_path: Path):
        meta = _meta_dict()
        del meta["schema_version"]
        with pytest.raises(FormatError, match="schema_version"):
            fmt.parse_meta(_write_meta(tmp_path / "meta.json", meta))

    @pytest.mark.parametrize("key", [k for k in fmt.META_KEYS if k != "schema_version"])
    def test_missing_key(self, tmp_path: Path, key: str):
        meta = _meta_dict()
        del meta[key]
        p = _write_meta(tmp_path / "meta.json", meta)
        with pytest.raises(FormatError, match="missing keys") as e:
            fmt.parse_meta(p)
        assert repr(key) in str(e.value)
        assert str(p) in str(e.value)

    def test_missing_several_keys_lists_all(self, tmp_path: Path):
        meta = _meta_dict()
        del meta["K"], meta["imu_hz"]
        with pytest.raises(FormatError) as e:
            fmt.parse_meta(_write_meta(tmp_path / "meta.json", meta))
        assert "'K'" in str(e.value) and "'imu_hz'" in str(e.value)

    @pytest.mark.parametrize(
        "key, value",
        [("K", np.eye(4)), ("T_body_cam0", np.eye(3)), ("T_body_imu", [1, 2, 3]), ("K", "eye")],
    )
    def test_bad_matrix_shapes(self, tmp_path: Path, key: str, value):
        meta = _meta_dict()
        meta[key] = value
        p = _write_meta(tmp_path / "meta.json", meta)
        with pytest.raises(FormatError) as e:
            fmt.parse_meta(p)
        assert str(p) in str(e.value)

    def test_bad_image_size(self, tmp_path: Path):
        meta = _meta_dict()
        meta["image_size"] = ["wide", "tall"]
        with pytest.raises(FormatError, match="image_size"):
            fmt.parse_meta(_write_meta(tmp_path / "meta.json", meta))

    def test_not_an_object(self, tmp_path: Path):
        p = tmp_path / "meta.json"
        p.write_text("[1, 2, 3]\n")
        with pytest.raises(FormatError, match="JSON object"):
            fmt.parse_meta(p)


# =========================================================================== Sequence
def _build_sequence(root: Path) -> dict:
    """A minimal complete sequence folder of N frames of W x H images, made with the writers.

    Returns the data written, to compare with what the reader gives back."""
    rng = _rng()
    t_ns = np.arange(N, dtype=np.int64) * 100_000_000 + 5
    _write_meta(root / "meta.json", _meta_dict())
    fmt.write_csv(root / "frames.csv", ["frame", "t_ns"], [[i, int(t)] for i, t in enumerate(t_ns)])
    data: dict = {"t_ns": t_ns, "rgb0": [], "rgb1": [], "depth": [], "inst": [], "flow": [], "valid": []}
    for i in range(N):
        rgb0 = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        rgb1 = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        depth = fmt.encode_depth(rng.uniform(1.0, 50.0, (H, W)), 300.0)
        inst = rng.integers(0, 3, (H, W)).astype(np.uint16)
        fmt.write_png(root / "cam0/rgb" / fmt.frame_name(i, "png"), rgb0)
        fmt.write_png(root / "cam1/rgb" / fmt.frame_name(i, "png"), rgb1)
        fmt.write_png(root / "cam0/depth" / fmt.frame_name(i, "png"), depth)
        fmt.write_png(root / "cam0/instance" / fmt.frame_name(i, "png"), inst)
        data["rgb0"].append(rgb0)
        data["rgb1"].append(rgb1)
        data["depth"].append(depth)
        data["inst"].append(inst)
    for i in range(N - 1):
        flow = rng.normal(size=(H, W, 2)).astype(np.float32)
        valid = rng.integers(0, 2, (H, W)).astype(np.uint8)
        fmt.write_flo(root / "cam0/flow" / fmt.frame_name(i, "flo"), flow)
        fmt.write_png(root / "cam0/flow_valid" / fmt.frame_name(i, "png"), valid)
        data["flow"].append(flow)
        data["valid"].append(valid)
    imu_t = np.arange(0, int(t_ns[-1]) + 1, 5_000_000)
    imu_rows = [[int(t), *map(float, rng.normal(size=6))] for t in imu_t]
    fmt.write_csv(root / "imu.csv", fmt.IMU_COLUMNS, imu_rows)
    data["T_cam0"] = _random_poses(rng, N)
    data["T_body"] = _random_poses(rng, N)
    fmt.write_tum(root / "gt/cam0.tum", t_ns, data["T_cam0"])
    fmt.write_tum(root / "gt/body.tum", t_ns, data["T_body"])
    obj_rows = []
    for i in range(N):
        obj_rows.append([i, int(t_ns[i]), 1, 2, 10.0 + i, 5.0, 0.5, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1, 7])
    fmt.write_csv(root / "gt/objects.csv", fmt.OBJECTS_COLUMNS, obj_rows)
    coco = {"images": [{"id": i, "width": W, "height": H} for i in range(N)], "annotations": [],
            "categories": [{"id": k, "name": v} for k, v in fmt.CLASSES.items()]}  # fmt: skip
    (root / "annotations").mkdir(parents=True, exist_ok=True)
    (root / "annotations/coco.json").write_text(fmt.dumps_json(coco))
    data["coco"] = coco
    data["imu_rows"] = imu_rows
    return data


@pytest.fixture
def seq_dir(tmp_path: Path) -> tuple[Path, dict]:
    root = tmp_path / "seq"
    return root, _build_sequence(root)


class TestSequence:
    def test_fixture_lists_every_required_file(self, seq_dir):
        root, _ = seq_dir
        for f in fmt.REQUIRED_FILES:
            assert (root / f).is_file(), f

    def test_opens_and_reads_back(self, seq_dir):
        root, data = seq_dir
        seq = fmt.Sequence(root)
        assert seq.n == N
        np.testing.assert_array_equal(seq.t_ns, data["t_ns"])
        assert (seq.meta.width, seq.meta.height) == (W, H)
        for i in range(N):
            np.testing.assert_array_equal(seq.rgb(i), data["rgb0"][i])
            np.testing.assert_array_equal(seq.rgb(i, cam=1), data["rgb1"][i])
            np.testing.assert_array_equal(seq.instance(i), data["inst"][i])
            d = seq.depth_m(i)
            assert d.dtype == np.float32 and d.shape == (H, W)
            np.testing.assert_allclose(d, data["depth"][i] * 0.01, rtol=1e-6)
        for i in range(N - 1):
            np.testing.assert_array_equal(seq.flow(i), data["flow"][i])
            v = seq.flow_valid(i)
            assert v.dtype == bool
            np.testing.assert_array_equal(v, data["valid"][i] > 0)
        np.testing.assert_allclose(seq.T_world_cam0, data["T_cam0"], atol=1e-8)
        np.testing.assert_allclose(seq.T_world_body, data["T_body"], atol=1e-8)
        imu = seq.imu()
        assert len(imu["t_ns"]) == len(data["imu_rows"]) and imu["t_ns"].dtype == np.int64
        obj = seq.objects()
        np.testing.assert_array_equal(obj["frame"], np.arange(N))
        assert obj["pixels"].dtype == np.int64
        T_obj = fmt.objects_rows_pose(obj, 2)
        np.testing.assert_allclose(T_obj, make_T(np.eye(3), [12.0, 5.0, 0.5]), atol=1e-12)
        assert seq.coco() == json.loads(json.dumps(data["coco"]))

    def test_path_helper(self, seq_dir):
        root, _ = seq_dir
        seq = fmt.Sequence(str(root))
        assert seq.path("cam0/flow", 1) == root / "cam0/flow/000001.flo"
        assert seq.path("cam1/rgb", 2) == root / "cam1/rgb/000002.png"

    def test_non_existent_folder(self, tmp_path: Path):
        p = tmp_path / "does-not-exist"
        with pytest.raises(FormatError, match="does not exist") as e:
            fmt.Sequence(p)
        assert str(p) in str(e.value)

    def test_folder_is_a_file(self, tmp_path: Path):
        p = tmp_path / "file"
        p.write_text("x")
        with pytest.raises(FormatError):
            fmt.Sequence(p)

    def test_empty_folder_missing_meta(self, tmp_path: Path):
        with pytest.raises(FormatError, match="meta.json") as e:
            fmt.Sequence(tmp_path)
        assert str(tmp_path) in str(e.value)

    @pytest.mark.parametrize("name", ["meta.json", "frames.csv"])
    def test_missing_meta_or_frames(self, seq_dir, name: str):
        root, _ = seq_dir
        (root / name).unlink()
        with pytest.raises(FormatError, match=f"{name} is missing"):
            fmt.Sequence(root)

    def test_missing_flow_file_named(self, seq_dir):
        root, _ = seq_dir
        fmt.Sequence(root)  # complete: opens
        (root / "cam0/flow/000001.flo").unlink()
        with pytest.raises(FormatError, match="cam0/flow/000001.flo") as e:
            fmt.Sequence(root)
        assert str(root) in str(e.value)
        seq = fmt.Sequence(root, check_files=False)  # opening without the check still works
        with pytest.raises(FormatError, match="000001.flo"):
            seq.flow(1)

    @pytest.mark.parametrize("name", [f for f in fmt.REQUIRED_FILES if f not in ("meta.json", "frames.csv")])
    def test_missing_required_file_named(self, seq_dir, name: str):
        root, _ = seq_dir
        (root / name).unlink()
        with pytest.raises(FormatError, match=name):
            fmt.Sequence(root)

    @pytest.mark.parametrize(
        "sub, i",
        [("cam0/rgb", 2), ("cam1/rgb", 0), ("cam0/depth", 1), ("cam0/instance", 2), ("cam0/flow_valid", 0)],
    )
    def test_missing_frame_file_named(self, seq_dir, sub: str, i: int):
        root, _ = seq_dir
        ext = {**fmt.FRAME_DIRS, **fmt.FLOW_DIRS}[sub]
        rel = f"{sub}/{fmt.frame_name(i, ext)}"
        (root / rel).unlink()
        with pytest.raises(FormatError, match=rel):
            fmt.Sequence(root)

    def test_missing_folder_named(self, seq_dir):
        root, _ = seq_dir
        shutil.rmtree(root / "cam1")
        with pytest.raises(FormatError, match="cam1/rgb/000000.png"):
            fmt.Sequence(root)

    def test_no_flow_for_last_frame_needed(self, seq_dir):
        root, _ = seq_dir
        assert not (root / "cam0/flow" / fmt.frame_name(N - 1, "flo")).exists()
        fmt.Sequence(root)

    def test_bad_meta_propagates(self, seq_dir):
        root, _ = seq_dir
        meta = _meta_dict()
        meta["schema_version"] = 99
        _write_meta(root / "meta.json", meta)
        with pytest.raises(FormatError, match="schema_version"):
            fmt.Sequence(root)

    def test_tum_times_differ_from_frames(self, seq_dir):
        root, data = seq_dir
        fmt.write_tum(root / "gt/cam0.tum", data["t_ns"] + 1, data["T_cam0"])
        seq = fmt.Sequence(root)
        with pytest.raises(FormatError, match="cam0.tum"):
            _ = seq.T_world_cam0
        fmt.write_tum(root / "gt/body.tum", data["t_ns"][:2], data["T_body"][:2])
        with pytest.raises(FormatError, match="body.tum"):
            _ = seq.T_world_body
