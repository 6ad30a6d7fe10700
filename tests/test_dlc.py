"""Tests for jaxneedle.dlc: DeepLabCut files and calibrations -> Sequence."""

from __future__ import annotations

import csv
import json
import math

import cv2
import numpy as np
import pytest

from jaxneedle.contract import load_sequence, save_sequence
from jaxneedle.dlc import (
    load_calibration,
    read_actions,
    read_calibration,
    read_dlc,
    sequence_from_dlc,
)

SCORER = "DLC_resnet50_needleJan1shuffle1_100000"
PARTS = ("tail", "b1", "b2", "tip", "b3")


def _random_table(rng, num_frames=12, parts=PARTS, nan_fraction=0.1):
    xy = rng.uniform(0, 256, size=(num_frames, len(parts), 2))
    lik = rng.uniform(0, 1, size=(num_frames, len(parts)))
    nan = rng.uniform(size=(num_frames, len(parts))) < nan_fraction
    xy[nan] = np.nan
    lik[nan] = np.nan
    return xy, lik


def write_dlc_csv(path, xy, lik, parts=PARTS, scorer=SCORER, individuals=None):
    """Write a DLC CSV by hand, as DLC does: 3 (or 4) header rows, index column."""
    rows = [["scorer"], ["bodyparts"], ["coords"]]
    if individuals is not None:
        rows.insert(1, ["individuals"])
    inds = individuals if individuals is not None else [None]
    for ind in inds:
        for p in parts:
            for coord in ("x", "y", "likelihood"):
                rows[0].append(scorer)
                if individuals is not None:
                    rows[1].append(ind)
                rows[-2].append(p)
                rows[-1].append(coord)
    xy = np.asarray(xy)
    lik = np.asarray(lik)
    if individuals is None:
        xy, lik = xy[:, None], lik[:, None]
    for t in range(xy.shape[0]):
        row = [str(t)]
        for i in range(xy.shape[1]):
            for p in range(len(parts)):
                for v in (xy[t, i, p, 0], xy[t, i, p, 1], lik[t, i, p]):
                    row.append("" if np.isnan(v) else repr(float(v)))
        rows.append(row)
    with open(path, "w", newline="") as handle:
        csv.writer(handle).writerows(rows)


def write_dlc_h5(path, xy, lik, parts=PARTS, scorer=SCORER, individuals=None):
    pd = pytest.importorskip("pandas")
    pytest.importorskip("tables")
    if individuals is None:
        cols = pd.MultiIndex.from_product(
            [[scorer], list(parts), ["x", "y", "likelihood"]],
            names=["scorer", "bodyparts", "coords"],
        )
        data = np.concatenate([xy, lik[..., None]], axis=-1).reshape(xy.shape[0], -1)
    else:
        cols = pd.MultiIndex.from_product(
            [[scorer], individuals, list(parts), ["x", "y", "likelihood"]],
            names=["scorer", "individuals", "bodyparts", "coords"],
        )
        data = np.concatenate([xy, lik[..., None]], axis=-1).reshape(xy.shape[0], -1)
    df = pd.DataFrame(data, columns=cols)
    df.to_hdf(path, key="df_with_missing", format="table", mode="w")


def _nan_equal(a, b):
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_allclose(np.nan_to_num(a), np.nan_to_num(b), rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------------------
# read_dlc
# ----------------------------------------------------------------------------------------


def test_read_csv_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    xy, lik = _random_table(rng)
    path = tmp_path / "cam0.csv"
    write_dlc_csv(path, xy, lik)
    table = read_dlc(path)
    assert table.scorer == SCORER
    assert table.bodyparts == PARTS
    assert table.xy.shape == (12, 5, 2) and table.xy.dtype == np.float64
    _nan_equal(table.xy, xy)
    _nan_equal(table.likelihood, lik)


def test_read_dlc_refuses_likelihoods_outside_unit_interval_and_folders(tmp_path):
    rng = np.random.default_rng(4)
    xy, lik = _random_table(rng, nan_fraction=0.0)
    lik[[0, 1], [0, 1]] = 1.0, 0.0  # the ends of [0, 1] are fine
    write_dlc_csv(tmp_path / "ok.csv", xy, lik)
    read_dlc(tmp_path / "ok.csv")
    lik[7, 2] = 5.0  # e.g. a shifted column
    lik[9, 3] = -0.5
    write_dlc_csv(tmp_path / "bad.csv", xy, lik)
    with pytest.raises(
        ValueError,
        match=rf"bad\.csv: body part '{PARTS[2]}', frame 7: "
        r"likelihood 5 is outside \[0, 1\] \(2 such values\)",
    ):
        read_dlc(tmp_path / "bad.csv")
    with pytest.raises(ValueError, match="is a folder, expected a DeepLabCut .csv or .h5 file"):
        read_dlc(tmp_path)


def test_read_csv_written_by_pandas(tmp_path):
    pd = pytest.importorskip("pandas")
    rng = np.random.default_rng(1)
    xy, lik = _random_table(rng, num_frames=7)
    cols = pd.MultiIndex.from_product(
        [[SCORER], list(PARTS), ["x", "y", "likelihood"]],
        names=["scorer", "bodyparts", "coords"],
    )
    df = pd.DataFrame(np.concatenate([xy, lik[..., None]], axis=-1).reshape(7, -1), columns=cols)
    df.to_csv(tmp_path / "p.csv")
    table = read_dlc(tmp_path / "p.csv")
    _nan_equal(table.xy, xy)
    _nan_equal(table.likelihood, lik)
    # A named index adds pandas' index-name row; it must be skipped.
    df.index.name = "frame"
    df.to_csv(tmp_path / "q.csv")
    table = read_dlc(tmp_path / "q.csv")
    _nan_equal(table.xy, xy)


def test_read_h5_matches_csv(tmp_path):
    rng = np.random.default_rng(2)
    xy, lik = _random_table(rng)
    write_dlc_h5(tmp_path / "cam0.h5", xy, lik)
    write_dlc_csv(tmp_path / "cam0.csv", xy, lik)
    a = read_dlc(tmp_path / "cam0.h5")
    b = read_dlc(tmp_path / "cam0.csv")
    assert a.scorer == b.scorer == SCORER
    assert a.bodyparts == b.bodyparts == PARTS
    _nan_equal(a.xy, b.xy)
    _nan_equal(a.likelihood, b.likelihood)


@pytest.mark.parametrize("fmt", ["csv", "h5"])
def test_multi_animal(tmp_path, fmt):
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 100, size=(5, 2, 3, 2))
    lik = rng.uniform(size=(5, 2, 3))
    parts = ("tail", "mid", "tip")
    writer = write_dlc_csv if fmt == "csv" else write_dlc_h5
    path = tmp_path / f"ma.{fmt}"
    writer(path, xy, lik, parts=parts, individuals=["needle1", "needle2"])
    with pytest.raises(ValueError, match="individual"):
        read_dlc(path)
    table = read_dlc(path, individual="needle2")
    assert table.bodyparts == parts
    np.testing.assert_allclose(table.xy, xy[:, 1])
    np.testing.assert_allclose(table.likelihood, lik[:, 1])
    with pytest.raises(ValueError, match="not in file"):
        read_dlc(path, individual="nobody")
    # A single individual is flattened without being named.
    single = tmp_path / f"single.{fmt}"
    writer(single, xy[:, :1], lik[:, :1], parts=parts, individuals=["needle1"])
    np.testing.assert_allclose(read_dlc(single).xy, xy[:, 0])


def test_read_errors(tmp_path):
    rng = np.random.default_rng(4)
    xy, lik = _random_table(rng, num_frames=3, nan_fraction=0)
    good = tmp_path / "good.csv"
    write_dlc_csv(good, xy, lik)
    lines = good.read_text().splitlines()

    bad_header = tmp_path / "bad_header.csv"
    bad_header.write_text("\n".join(["frame,a,b"] + lines[3:]) + "\n")
    with pytest.raises(ValueError, match=r"bad_header\.csv.*scorer.*bodyparts.*coords"):
        read_dlc(bad_header)

    no_lik = tmp_path / "no_lik.csv"
    rows = [line.split(",") for line in lines]
    keep = [0] + [j for j in range(1, len(rows[0])) if rows[2][j] != "likelihood" or j > 3]
    no_lik.write_text("\n".join(",".join(r[j] for j in keep) for r in rows) + "\n")
    with pytest.raises(ValueError, match=r"no_lik\.csv.*'tail'.*likelihood"):
        read_dlc(no_lik)

    text = tmp_path / "text.csv"
    rows[4][2] = "abc"
    text.write_text("\n".join(",".join(r) for r in rows) + "\n")
    with pytest.raises(ValueError, match=r"text\.csv: line 5, column 3 .*'abc'"):
        read_dlc(text)

    with pytest.raises(FileNotFoundError):
        read_dlc(tmp_path / "missing.csv")

    two_scorers = tmp_path / "two.csv"
    rows = [line.split(",") for line in lines]
    rows[0][-1] = "other"
    two_scorers.write_text("\n".join(",".join(r) for r in rows) + "\n")
    with pytest.raises(ValueError, match="one scorer"):
        read_dlc(two_scorers)


# ----------------------------------------------------------------------------------------
# Calibration
# ----------------------------------------------------------------------------------------

K0 = np.array([[300.0, 0.0, 128.0], [0.0, 310.0, 120.0], [0.0, 0.0, 1.0]])
K1 = np.array([[305.0, 0.0, 130.0], [0.0, 305.0, 126.0], [0.0, 0.0, 1.0]])
RVEC = np.array([0.01, -0.05, 0.02])
TVEC = np.array([-0.005, 0.0001, 0.0002])


def _rig():
    r = cv2.Rodrigues(RVEC)[0]
    t1 = np.eye(4)
    t1[:3, :3] = r
    t1[:3, 3] = TVEC
    return np.stack([np.eye(4), t1])


def _write_stereo_yaml(path, d1=None, d2=None, names=("K1", "K2"), size_key="wh", r_as_vec=False):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write(names[0], K0)
    fs.write(names[1], K1)
    if d1 is not None:
        fs.write("D1", np.asarray(d1, dtype=np.float64).reshape(1, -1))
    if d2 is not None:
        fs.write("D2", np.asarray(d2, dtype=np.float64).reshape(1, -1))
    fs.write("R", RVEC.reshape(3, 1) if r_as_vec else cv2.Rodrigues(RVEC)[0])
    fs.write("T", TVEC.reshape(3, 1))
    if size_key == "wh":
        fs.write("image_width", 256)
        fs.write("image_height", 240)
    elif size_key == "size":
        fs.write("image_size", np.array([[256.0, 240.0]]))
    fs.release()


@pytest.mark.parametrize(
    "ext,names,size_key,r_as_vec",
    [
        ("yaml", ("K1", "K2"), "wh", False),
        ("yml", ("M1", "M2"), "size", True),
        ("xml", ("K1", "K2"), "wh", False),
    ],
)
def test_calibration_opencv_stereo(tmp_path, ext, names, size_key, r_as_vec):
    path = tmp_path / f"stereo.{ext}"
    _write_stereo_yaml(path, names=names, size_key=size_key, r_as_vec=r_as_vec)
    intr, extr, size = load_calibration(path)
    np.testing.assert_allclose(intr, np.stack([K0, K1]))
    np.testing.assert_allclose(extr, _rig(), atol=1e-12)
    np.testing.assert_array_equal(size, [[256, 240], [256, 240]])
    assert size.dtype == np.int64
    # Translations in mm -> metres.
    _, extr_mm, _ = load_calibration(path, unit_m=1e-3)
    np.testing.assert_allclose(extr_mm[1, :3, 3], TVEC * 1e-3)


def test_calibration_opencv_mono_and_missing_size(tmp_path):
    path = tmp_path / "mono.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K0)
    fs.write("distortion_coefficients", np.array([[0.1, -0.02, 0.0, 0.0, 0.0]]))
    fs.release()
    with pytest.raises(ValueError, match="image size"):
        load_calibration(path)
    cal = read_calibration(path, image_size=(640, 480))
    np.testing.assert_allclose(cal.intrinsics[0], K0)
    np.testing.assert_allclose(cal.extrinsics[0], np.eye(4))
    np.testing.assert_array_equal(cal.image_size, [[640, 480]])
    np.testing.assert_allclose(cal.distortion[0, :5], [0.1, -0.02, 0, 0, 0])
    assert cal.distortion.shape == (1, 14)


def test_calibration_json_and_npz(tmp_path):
    rig = _rig()
    data = {
        "cameras": [
            {"K": K0.tolist(), "image_size": [256, 240]},
            {"K": K1.tolist(), "T_cam_ref": rig[1].tolist(), "image_size": [320, 200]},
        ]
    }
    jpath = tmp_path / "cal.json"
    jpath.write_text(json.dumps(data))
    intr, extr, size = load_calibration(jpath)
    np.testing.assert_allclose(intr, np.stack([K0, K1]))
    np.testing.assert_allclose(extr, rig)
    np.testing.assert_array_equal(size, [[256, 240], [320, 200]])

    npath = tmp_path / "cal.npz"
    np.savez(npath, intrinsics=intr, extrinsics=extr, image_size=size)
    intr2, extr2, size2 = load_calibration(npath)
    np.testing.assert_array_equal(intr2, intr)
    np.testing.assert_array_equal(extr2, extr)
    np.testing.assert_array_equal(size2, size)


def test_calibration_errors(tmp_path):
    bad_k = tmp_path / "bad.json"
    bad_k.write_text(json.dumps({"cameras": [{"K": [[1, 0], [0, 1]], "image_size": [4, 4]}]}))
    with pytest.raises(ValueError, match=r"bad\.json: camera 0: K"):
        load_calibration(bad_k)
    not_rigid = tmp_path / "scaled.json"
    t = np.eye(4)
    t[0, 0] = 2.0
    not_rigid.write_text(
        json.dumps({"cameras": [{"K": K0.tolist(), "T_cam_ref": t.tolist(), "image_size": [4, 4]}]})
    )
    with pytest.raises(ValueError, match=r"scaled\.json: camera 0: extrinsics: .*not orthonormal"):
        load_calibration(not_rigid)
    missing = tmp_path / "missing.npz"
    np.savez(missing, intrinsics=K0[None])
    with pytest.raises(ValueError, match=r"missing key\(s\)"):
        load_calibration(missing)
    empty = tmp_path / "empty.yaml"
    fs = cv2.FileStorage(str(empty), cv2.FILE_STORAGE_WRITE)
    fs.write("something", 1)
    fs.release()
    with pytest.raises(ValueError, match="K1/K2"):
        load_calibration(empty)
    with pytest.raises(ValueError, match="unknown calibration format"):
        (tmp_path / "cal.txt").write_text("x")
        load_calibration(tmp_path / "cal.txt")


def test_calibration_checks_match_the_contract_and_name_the_problem(tmp_path):
    """A rotation 3e-6 off orthonormal fails here, as the sequence contract would fail it
    later (same tolerance), with the file's name and the size of the error; non-finite
    values are called non-finite, not a wrong shape."""
    t = np.eye(4)
    t[:3, :3] += 3e-6 * np.eye(3)
    off = tmp_path / "off.json"
    off.write_text(
        json.dumps({"cameras": [{"K": K0.tolist(), "T_cam_ref": t.tolist(), "image_size": [4, 4]}]})
    )
    with pytest.raises(ValueError, match=r"off\.json: camera 0: extrinsics: .*= 6e-06 > 1e-06"):
        load_calibration(off)
    k = K0.copy()
    k[0, 2] = np.nan
    nan_k = tmp_path / "nan_k.npz"
    np.savez(nan_k, intrinsics=k[None], extrinsics=np.eye(4)[None], image_size=[[4, 4]])
    with pytest.raises(ValueError, match=r"nan_k\.npz: camera 0: K: expected finite entries"):
        load_calibration(nan_k)
    nan_d = tmp_path / "nan_d.npz"
    np.savez(
        nan_d,
        intrinsics=K0[None],
        extrinsics=np.eye(4)[None],
        image_size=[[4, 4]],
        distortion=[[0.1, np.nan, 0.0, 0.0, 0.0]],
    )
    with pytest.raises(ValueError, match="distortion: expected finite coefficients"):
        read_calibration(nan_d)


def test_npz_calibration_without_image_size_takes_the_given_one(tmp_path):
    path = tmp_path / "nosize.npz"
    np.savez(path, intrinsics=np.stack([K0, K1]), extrinsics=np.stack(_rig()))
    with pytest.raises(ValueError, match=r"camera 0: no image size.*--image-size"):
        load_calibration(path)
    _, _, size = load_calibration(path, image_size=(640, 480))
    np.testing.assert_array_equal(size, [[640, 480], [640, 480]])
    # a file that stores a size must agree with a given one
    sized = tmp_path / "sized.npz"
    np.savez(
        sized, intrinsics=K0[None], extrinsics=np.eye(4)[None], image_size=np.array([[256, 240]])
    )
    np.testing.assert_array_equal(load_calibration(sized, image_size=(256, 240))[2], [[256, 240]])
    with pytest.raises(ValueError, match=r"image size \[256, 240\] differs .*\[640, 480\]"):
        load_calibration(sized, image_size=(640, 480))


# ----------------------------------------------------------------------------------------
# sequence_from_dlc
# ----------------------------------------------------------------------------------------


def _json_cal(tmp_path, dists=(None, None)):
    cams = []
    for k, t, d in zip((K0, K1), _rig(), dists, strict=True):
        cam = {"K": k.tolist(), "T_cam_ref": t.tolist(), "image_size": [256, 240]}
        if d is not None:
            cam["dist"] = list(d)
        cams.append(cam)
    path = tmp_path / "cal.json"
    path.write_text(json.dumps({"cameras": cams}))
    return path


def test_sequence_mapping_threshold_nan(tmp_path):
    rng = np.random.default_rng(5)
    tables = [_random_table(rng, num_frames=20, nan_fraction=0.1) for _ in range(2)]
    files = [tmp_path / "cam0.csv", tmp_path / "cam1.h5"]
    for c, (xy, lik) in enumerate(tables):
        # Exactly-at-threshold likelihoods are valid, just below are not.
        lik[0, 0] = 0.6
        lik[1, 0] = np.nextafter(0.6, 0.0)
        # NaN coordinate with a high likelihood is not valid.
        xy[2, 3, 0] = np.nan
        lik[2, 3] = 0.99
        (write_dlc_csv if c == 0 else write_dlc_h5)(files[c], xy, lik)
    cal = _json_cal(tmp_path)
    actions = rng.normal(size=(20, 6)) * 1e-3
    apath = tmp_path / "actions.csv"
    with open(apath, "w", newline="") as handle:
        w = csv.writer(handle)
        w.writerow(["dbx", "dby", "dbz", "dqx", "dqy", "dqz"])
        w.writerows(actions.tolist())

    seq = sequence_from_dlc(files, cal, radius_m=0.005, arc_rad=3 * math.pi / 4, actions=apath)
    assert seq.tail.shape == (20, 2, 2) and seq.body.shape == (20, 2, 3, 2)
    assert seq.needle_radius == 0.005 and seq.needle_arc == pytest.approx(3 * math.pi / 4)
    np.testing.assert_allclose(seq.actions, actions)
    np.testing.assert_allclose(seq.intrinsics, np.stack([K0, K1]))
    # Default body = every other part in file order: b1, b2, b3.
    order = {"tail": 0, "tip": 3, "body": [1, 2, 4]}
    for c, (xy, lik) in enumerate(tables):
        ok = np.all(np.isfinite(xy), axis=-1) & np.isfinite(lik) & (lik >= 0.6)
        np.testing.assert_array_equal(seq.tail_valid[:, c], ok[:, order["tail"]])
        np.testing.assert_array_equal(seq.tip_valid[:, c], ok[:, order["tip"]])
        np.testing.assert_array_equal(seq.body_valid[:, c], ok[:, order["body"]])
        v = seq.tail_valid[:, c]
        np.testing.assert_allclose(seq.tail[v, c], xy[v, order["tail"]])
        vb = seq.body_valid[:, c]
        np.testing.assert_allclose(seq.body[:, c][vb], xy[:, order["body"]][vb])
    assert seq.tail_valid[0, 0] and not seq.tail_valid[1, 0]
    assert not seq.tip_valid[2, 0]
    assert np.all(seq.tail[~seq.tail_valid] == 0.0) and np.all(seq.body[~seq.body_valid] == 0.0)
    # The result satisfies the file contract and survives a save / load round trip.
    save_sequence(tmp_path / "dlc_seq.npz", seq)
    back = load_sequence(tmp_path / "dlc_seq.npz")
    np.testing.assert_array_equal(back.tail, seq.tail)
    np.testing.assert_array_equal(back.body_valid, seq.body_valid)
    np.testing.assert_array_equal(back.actions, seq.actions)

    # Explicit mapping and a different threshold.
    seq2 = sequence_from_dlc(
        files, cal, 0.005, 2.0, likelihood_threshold=0.0, tail="tip", tip="tail", body=["b3"]
    )
    assert seq2.body.shape == (20, 2, 1, 2)
    xy0, lik0 = tables[0]
    ok = np.all(np.isfinite(xy0[:, 4]), axis=-1) & np.isfinite(lik0[:, 4])
    np.testing.assert_array_equal(seq2.body_valid[:, 0, 0], ok)
    np.testing.assert_allclose(seq2.tail[seq2.tail_valid[:, 0], 0], xy0[seq2.tail_valid[:, 0], 3])


def test_sequence_undistorts(tmp_path):
    rng = np.random.default_rng(6)
    dist0 = np.array([-0.25, 0.08, 0.001, -0.0015, 0.0])
    dist1 = np.array([0.1, -0.03, 0.0, 0.0, 0.01])
    cal = _json_cal(tmp_path, dists=(dist0, dist1))
    rig = _rig()
    # 3D keypoints in front of camera 0, projected with distortion (OpenCV as oracle).
    pts = rng.uniform([-0.02, -0.02, 0.08], [0.02, 0.02, 0.12], size=(10, 5, 3))
    files, pinhole = [], []
    for c, (k, d) in enumerate(zip((K0, K1), (dist0, dist1), strict=True)):
        rvec = cv2.Rodrigues(rig[c][:3, :3])[0]
        tvec = rig[c][:3, 3]
        distorted = cv2.projectPoints(pts.reshape(-1, 3), rvec, tvec, k, d)[0].reshape(10, 5, 2)
        ideal = cv2.projectPoints(pts.reshape(-1, 3), rvec, tvec, k, None)[0].reshape(10, 5, 2)
        pinhole.append(ideal)
        files.append(tmp_path / f"u{c}.csv")
        write_dlc_csv(files[-1], distorted, np.ones((10, 5)))
    seq = sequence_from_dlc(files, cal, 0.005, 2.3)
    for c in range(2):
        np.testing.assert_allclose(seq.tail[:, c], pinhole[c][:, 0], atol=2e-3)
        np.testing.assert_allclose(seq.tip[:, c], pinhole[c][:, 3], atol=2e-3)
        np.testing.assert_allclose(seq.body[:, c], pinhole[c][:, [1, 2, 4]], atol=2e-3)
        # The distortion is large enough that skipping undistortion would be visible.
        raw = read_dlc(files[c]).xy
        assert np.max(np.abs(raw - pinhole[c])) > 0.5
    seq_raw = sequence_from_dlc(files, cal, 0.005, 2.3, undistort=False)
    np.testing.assert_allclose(seq_raw.tail[:, 0], read_dlc(files[0]).xy[:, 0])


def test_sequence_errors(tmp_path):
    rng = np.random.default_rng(7)
    cal = _json_cal(tmp_path)
    xy, lik = _random_table(rng, num_frames=6, nan_fraction=0)
    write_dlc_csv(tmp_path / "a.csv", xy, lik)
    write_dlc_csv(tmp_path / "b.csv", xy[:5], lik[:5])
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    with pytest.raises(ValueError, match="frames"):
        sequence_from_dlc([a, b], cal, 0.005, 2.0)
    with pytest.raises(ValueError, match="expected 2 files"):
        sequence_from_dlc([a], cal, 0.005, 2.0)
    with pytest.raises(ValueError, match=r"\['needle_end'\] not found"):
        sequence_from_dlc([a, a], cal, 0.005, 2.0, tail="needle_end")
    with pytest.raises(ValueError, match="radius_m"):
        sequence_from_dlc([a, a], cal, -1.0, 2.0)
    with pytest.raises(ValueError, match="arc_rad"):
        sequence_from_dlc([a, a], cal, 0.005, 7.0)
    with pytest.raises(ValueError, match="distinct"):
        sequence_from_dlc([a, a], cal, 0.005, 2.0, body=["tail", "b1"])
    bad_actions = tmp_path / "act.csv"
    bad_actions.write_text("1,2,3,4,5,6\n1,2,3\n")
    with pytest.raises(ValueError, match=r"act\.csv: row 2: expected 6 numbers"):
        sequence_from_dlc([a, a], cal, 0.005, 2.0, actions=bad_actions)
    short = tmp_path / "short.csv"
    short.write_text("\n".join(["0,0,0,0,0,0"] * 3) + "\n")
    with pytest.raises(ValueError, match="expected 6 action rows, got 3"):
        sequence_from_dlc([a, a], cal, 0.005, 2.0, actions=short)


def test_read_actions_no_header(tmp_path):
    path = tmp_path / "a.csv"
    values = np.arange(18.0).reshape(3, 6) * 0.1
    path.write_text("\n".join(",".join(repr(float(v)) for v in row) for row in values) + "\n\n")
    np.testing.assert_allclose(read_actions(path), values)


def _write_npz_calibration(path, **changes):
    arrays = {
        "intrinsics": np.stack([K0, K1]),
        "extrinsics": _rig(),
        "image_size": [[256, 240]] * 2,
    }
    arrays.update(changes)
    np.savez(path, **arrays)
    return path


def test_corrupt_calibration_files_name_the_file_and_field(tmp_path):
    """Damaged or mistyped calibrations end in a ValueError naming the file (and the
    field), never in an OpenCV, zipfile or NumPy exception."""
    good = _write_npz_calibration(tmp_path / "good.npz")
    cases = {
        "bad.yaml": (b"garbage: [1,2\n  : x", r"bad\.yaml: not a valid OpenCV YAML/XML"),
        "trunc.npz": (good.read_bytes()[:300], r"calibration '.*trunc\.npz' is corrupt"),
        "text.npz": (b"abc", r"calibration '.*text\.npz' is not an \.npz archive"),
        "binary.json": (b"\xaf\x00\x01", r"binary\.json: invalid JSON"),
    }
    for name, (content, message) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=message):
            read_calibration(tmp_path / name)

    single = tmp_path / "single.npz"
    with open(single, "wb") as handle:
        np.save(handle, np.eye(3))
    with pytest.raises(ValueError, match=r"single\.npz' holds a single \.npy array"):
        read_calibration(single)
    odd = _write_npz_calibration(tmp_path / "odd.npz", distortion=np.zeros(3))
    with pytest.raises(ValueError, match=r"odd\.npz: distortion: expected \(C, k\).*\(3,\)"):
        read_calibration(odd)
    pickled = _write_npz_calibration(tmp_path / "obj.npz", intrinsics=np.array([None], object))
    with pytest.raises(ValueError, match=r"obj\.npz: intrinsics: expected a numeric array"):
        read_calibration(pickled)
    text_size = _write_npz_calibration(tmp_path / "tsize.npz", image_size=[["a", "b"]] * 2)
    with pytest.raises(ValueError, match=r"tsize\.npz: image_size: expected numbers"):
        read_calibration(text_size)
    bad_size = tmp_path / "size.json"
    bad_size.write_text(json.dumps({"cameras": [{"K": K0.tolist(), "image_size": "abc"}]}))
    with pytest.raises(ValueError, match=r"size\.json: camera 0: image_size: .*got 'abc'"):
        read_calibration(bad_size)
    # One distortion row per camera still reads (and a single camera's may be flat).
    dist = np.array([[0.1, 0.0, 0.0, 0.0, 0.0]] * 2)
    cal = read_calibration(_write_npz_calibration(tmp_path / "d.npz", distortion=dist))
    np.testing.assert_array_equal(cal.distortion[:, :5], dist)


def test_unreadable_camera_files_name_the_file(tmp_path):
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\xaf\x00\x01\x02")
    with pytest.raises(ValueError, match=r"binary\.csv: expected a DeepLabCut CSV \(UTF-8"):
        read_dlc(binary)
    with pytest.raises(ValueError, match=r"binary\.csv: expected a CSV of actions \(UTF-8"):
        read_actions(binary)
    pytest.importorskip("pandas")
    pytest.importorskip("tables")
    not_hdf5 = tmp_path / "cam.h5"
    not_hdf5.write_bytes(b"hello")
    with pytest.raises(ValueError, match=r"cam\.h5: cannot read it as HDF5.*signature"):
        read_dlc(not_hdf5)
