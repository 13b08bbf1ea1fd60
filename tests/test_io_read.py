"""read_frames: every supported input, fps rules, ROI, colour rule and clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from vibalign import FrameBatch, InputError, Pose
from vibalign.io import read_frames

T, H, W = 12, 16, 20


def _ramp(t=T, h=H, w=W, dtype=np.uint8):
    x = (np.arange(t)[:, None, None] * 10 + np.arange(h)[:, None] + 2 * np.arange(w)) % 200
    return x.astype(dtype)


def test_npy_needs_fps_and_gives_frames(tmp_path):
    p = tmp_path / "a.npy"
    np.save(p, _ramp())
    with pytest.raises(InputError, match="give fps"):
        read_frames(p)
    b = read_frames(p, fps=25)
    assert isinstance(b, FrameBatch)
    assert b.fs == 25.0 and b.timestamps is None
    np.testing.assert_array_equal(b.frames, _ramp())
    assert b.meta["fs_source"] == "given" and b.meta["format"] == "npy"


def test_npz_fs_timestamps_and_override(tmp_path):
    p = tmp_path / "a.npz"
    ts = np.arange(T) / 30.0
    np.savez(p, frames=_ramp(), fs=30.0, timestamps=ts)
    b = read_frames(p)
    assert b.fs == 30.0 and b.meta["fs_source"] == "file"
    np.testing.assert_allclose(b.timestamps, ts)
    assert read_frames(p, fps=12.5).fs == 12.5


def test_npz_missing_frames_key(tmp_path):
    p = tmp_path / "a.npz"
    np.savez(p, images=_ramp())
    with pytest.raises(InputError, match="'frames'"):
        read_frames(p, fps=30)


def test_roi_crop_and_validation(tmp_path):
    p = tmp_path / "a.npy"
    np.save(p, _ramp())
    b = read_frames(p, fps=30, roi=(2, 3, 5, 4))
    np.testing.assert_array_equal(b.frames, _ramp()[:, 3:7, 2:7])
    assert b.meta["roi"] == [2, 3, 5, 4]
    with pytest.raises(InputError, match="does not fit"):
        read_frames(p, fps=30, roi=(18, 0, 5, 4))


def test_colour_npy_uses_bt601_rounded(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8)
    p = tmp_path / "c.npy"
    np.save(p, rgb)
    b = read_frames(p, fps=30)
    expect = np.rint(0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2])
    assert b.frames.dtype == np.uint8
    np.testing.assert_array_equal(b.frames, expect.astype(np.uint8))


def test_hdf5_dataset_and_attrs(tmp_path):
    h5py = pytest.importorskip("h5py")
    p = tmp_path / "a.h5"
    with h5py.File(p, "w") as f:
        d = f.create_dataset("scan/bmode", data=_ramp(dtype=np.uint16))
        d.attrs["fs"] = 20.0
        f.create_dataset("scan/timestamps", data=np.arange(T) / 20.0)
        f.create_dataset("other", data=np.zeros((3, 4, 5)))
    with pytest.raises(InputError, match="give dataset"):
        read_frames(p)
    b = read_frames(p, dataset="scan/bmode")
    assert b.fs == 20.0 and b.frames.dtype == np.uint16
    np.testing.assert_allclose(b.timestamps, np.arange(T) / 20.0)
    with pytest.raises(InputError, match="no dataset"):
        read_frames(p, dataset="nope")


def test_hdf5_default_frames_dataset(tmp_path):
    h5py = pytest.importorskip("h5py")
    p = tmp_path / "b.hdf5"
    with h5py.File(p, "w") as f:
        f.create_dataset("frames", data=_ramp().astype(np.float32))
        f.attrs["fps"] = 15
    b = read_frames(p)
    assert b.fs == 15.0 and b.frames.dtype == np.float32


def test_image_folder_natural_sort(tmp_path):
    cv2 = pytest.importorskip("cv2")
    frames = _ramp()
    for i, img in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"frame{i}.png"), img)  # frame10 after frame9
    (tmp_path / "notes.txt").write_text("ignored")
    with pytest.raises(InputError, match="give fps"):
        read_frames(tmp_path)
    b = read_frames(tmp_path, fps=10)
    np.testing.assert_array_equal(b.frames, frames)
    assert b.meta["files"] == T


def test_image_folder_colour_bgr_and_16bit(tmp_path):
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (3, 8, 9, 3), dtype=np.uint8)
    for i, img in enumerate(rgb):
        cv2.imwrite(str(tmp_path / f"{i}.png"), img[..., ::-1])  # OpenCV writes BGR
    b = read_frames(tmp_path, fps=10)
    expect = np.rint(0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2])
    np.testing.assert_array_equal(b.frames, expect.astype(np.uint8))
    d16 = tmp_path / "d16"
    d16.mkdir()
    for i in range(3):
        cv2.imwrite(str(d16 / f"{i}.tif"), np.full((4, 5), 1000 * (i + 1), np.uint16))
    b16 = read_frames(d16, fps=10)
    assert b16.frames.dtype == np.uint16 and b16.frames[2, 0, 0] == 3000


def test_image_folder_errors(tmp_path):
    cv2 = pytest.importorskip("cv2")
    with pytest.raises(InputError, match="no frames"):
        read_frames(tmp_path, fps=10)
    cv2.imwrite(str(tmp_path / "0.png"), np.zeros((4, 5), np.uint8))
    with pytest.raises(InputError, match="need at least 2"):
        read_frames(tmp_path, fps=10)
    cv2.imwrite(str(tmp_path / "1.png"), np.zeros((5, 5), np.uint8))
    with pytest.raises(InputError, match="must match"):
        read_frames(tmp_path, fps=10)
    cv2.imwrite(str(tmp_path / "1.png"), np.zeros((4, 5), np.uint8))
    (tmp_path / "2.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match=r"2\.png"):
        read_frames(tmp_path, fps=10)


def _write_mp4(path, frames, fps=30):
    av = pytest.importorskip("av")
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "yuv420p"
        stream.options = {"qp": "0"}
        for img in frames:
            rgb = np.repeat(img[..., None], 3, axis=2)
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def test_mp4_fps_timestamps_and_values(tmp_path):
    p = tmp_path / "v.mp4"
    frames = np.repeat(np.repeat(_ramp(t=20) + 20, 1, 0), 1, 1)
    _write_mp4(p, frames, fps=25)
    b = read_frames(p)
    assert b.frames.shape == frames.shape
    assert b.fs == pytest.approx(25.0)
    np.testing.assert_allclose(np.diff(b.timestamps), 1 / 25.0, rtol=1e-6)
    assert np.max(np.abs(b.frames.astype(int) - frames.astype(int))) <= 3
    assert read_frames(p, fps=10).fs == 10.0


def test_mp4_opencv_fallback(tmp_path, monkeypatch):
    pytest.importorskip("cv2")
    p = tmp_path / "v.mp4"
    frames = _ramp(t=10) + 20
    _write_mp4(p, frames, fps=20)
    import vibalign.io._read as rd

    monkeypatch.setattr(rd, "_read_video_av", None)
    monkeypatch.setattr(rd, "_read_video", rd._read_video_cv2)
    b = read_frames(p)
    assert b.frames.shape == frames.shape and b.fs == pytest.approx(20.0)
    assert b.meta["reader"] == "opencv"


@pytest.mark.parametrize("content", [b"", b"garbage" * 100])
def test_corrupt_or_empty_video(tmp_path, content):
    p = tmp_path / "bad.mp4"
    p.write_bytes(content)
    with pytest.raises(InputError, match=r"bad\.mp4"):
        read_frames(p)


def _write_dicom(path, frames, **tags):
    pydicom = pytest.importorskip("pydicom")
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.3.1"  # US multi-frame
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "US"
    ds.Rows, ds.Columns = frames.shape[1], frames.shape[2]
    ds.NumberOfFrames = frames.shape[0]
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = ds.BitsStored = 8
    ds.HighBit = 7
    ds.PixelRepresentation = 0
    ds.PixelData = frames.astype(np.uint8).tobytes()
    for k, v in tags.items():
        setattr(ds, k, v)
    ds.save_as(str(path), enforce_file_format=True)
    return pydicom


def test_dicom_frame_time_and_cine_rate(tmp_path):
    frames = _ramp()
    p = tmp_path / "cine.dcm"
    _write_dicom(p, frames, FrameTime=40.0, FrameTimeVector=[0.0] + [40.0] * (T - 1))
    b = read_frames(p)
    assert b.fs == pytest.approx(25.0) and b.meta["fs_tag"] == "FrameTime"
    np.testing.assert_array_equal(b.frames, frames)
    np.testing.assert_allclose(b.timestamps, np.arange(T) * 0.04)
    q = tmp_path / "noext"
    _write_dicom(q, frames, CineRate=18)
    b = read_frames(q)
    assert b.fs == 18.0 and b.meta["fs_tag"] == "CineRate"
    r = tmp_path / "r.dcm"
    _write_dicom(r, frames)
    with pytest.raises(InputError, match="give fps"):
        read_frames(r)


def test_dicom_errors(tmp_path):
    pytest.importorskip("pydicom")
    p = tmp_path / "bad.dcm"
    p.write_bytes(b"\0" * 10)
    with pytest.raises(InputError, match=r"bad\.dcm"):
        read_frames(p)
    q = tmp_path / "one.dcm"
    _write_dicom(q, _ramp(t=1), FrameTime=40.0)
    with pytest.raises(InputError, match="single frame"):
        read_frames(q)


@pytest.mark.parametrize(
    ("name", "match"),
    [("x.png", "single image"), ("x.xyz", "unknown input type"), ("missing.npy", "no such")],
)
def test_unsupported_or_missing(tmp_path, name, match):
    p = tmp_path / name
    if not name.startswith("missing"):
        p.write_bytes(b"abc")
    with pytest.raises(InputError, match=match):
        read_frames(p, fps=30)


def test_bad_arrays(tmp_path):
    p = tmp_path / "a.npy"
    np.save(p, np.zeros((1, 4, 4)))
    with pytest.raises(InputError, match="at least 2"):
        read_frames(p, fps=30)
    np.save(p, np.zeros((4, 4)))
    with pytest.raises(InputError, match="single"):
        read_frames(p, fps=30)
    np.save(p, np.zeros((2, 3, 4, 5, 6)))
    with pytest.raises(InputError, match="shape"):
        read_frames(p, fps=30)
    (tmp_path / "c.npy").write_bytes(b"corrupt")
    with pytest.raises(InputError, match=r"c\.npy"):
        read_frames(tmp_path / "c.npy", fps=30)
    np.save(p, _ramp())
    with pytest.raises(InputError, match="fps"):
        read_frames(p, fps=-3)


def test_bag_dispatch_guarded(tmp_path, monkeypatch):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"")
    import sys

    import vibalign.io

    monkeypatch.setitem(sys.modules, "vibalign.io._bags", None)  # as if not installed
    monkeypatch.delattr(vibalign.io, "_bags", raising=False)
    with pytest.raises(InputError, match="ROS bags"):
        read_frames(p)


def test_session_file_reads_only_completed_acquisitions(tmp_path):
    from vibalign.session import Acquisition, H5SessionWriter

    rng = np.random.default_rng(0)
    path = tmp_path / "session.h5"
    writer = H5SessionWriter(path)
    writer.begin({"axis": "translation"}, {})
    windows = []
    for i in range(3):
        frames = rng.integers(0, 255, size=(8, 6, 5), dtype=np.uint8)
        windows.append(frames)
        batch = FrameBatch(frames, fs=20.0, timestamps=np.arange(8) / 20.0 + i)
        writer.add(Acquisition(index=i, pose=Pose(), position=0.0, energy=0.0, frames=batch))
    writer.end("converged", "")
    writer.close()
    batch = read_frames(path)
    np.testing.assert_array_equal(batch.frames, np.concatenate(windows))
    assert batch.fs == 20.0 and batch.meta["format"] == "vibalign-session"
