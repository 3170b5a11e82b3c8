"""The HDF5 map: round trip and atomic writing."""

import numpy as np
import pytest

from reloc.core.camera import PRESETS
from reloc.core.errors import MapError
from reloc.features.orb import OrbConfig
from reloc.mapfile.mapdb import Features, FrameTable, MapData, read_map, write_map


def _fake_map(n_frames=3, per_frame=5, seed=0, orb_keypoints=False) -> MapData:
    """Random content, geometrically consistent: the world points are the camera points
    moved by the frame's pose, depth their z (NaN rows where no depth). orb_keypoints:
    integer octaves and the size ORB gives each (the compact keypoint columns)."""
    from reloc.core.geometry import quats_xyzw_to_matrices

    rng = np.random.default_rng(seed)
    n = n_frames * per_frame
    poses = np.hstack([rng.normal(size=(n_frames, 3)), rng.normal(size=(n_frames, 4))])
    depth = np.where(rng.random(n) < 0.2, np.nan, rng.uniform(0.5, 4, n)).astype(np.float32)
    pc = np.column_stack([rng.normal(size=(n, 2)), depth]).astype(np.float32)
    pc[np.isnan(depth)] = np.nan
    frame = np.repeat(np.arange(n_frames), per_frame)
    R = quats_xyzw_to_matrices(poses[:, 3:])[frame]
    pw = (np.einsum("nij,nj->ni", R, pc.astype(np.float64)) + poses[frame, :3])
    kp = rng.uniform(0, 600, (n, 6)).astype(np.float32)
    if orb_keypoints:
        kp[:, 4] = rng.integers(0, 8, n)
        kp[:, 2] = (31 * 1.2 ** kp[:, 4]).astype(np.float32)
    feats = Features(
        keypoints=kp,
        keypoints_undist=rng.uniform(0, 600, (n, 2)).astype(np.float32),
        descriptors=rng.integers(0, 256, (n, 32), dtype=np.uint8),
        depth_m=depth,
        points_cam=pc,
        points_world=pw.astype(np.float32),
    )
    frames = FrameTable(
        index=np.arange(n_frames, dtype=np.int64) * 2 + 1,
        timestamp_s=1305031102.0 + np.arange(n_frames) * 0.1,
        rgb=[f"rgb/{i}.png" for i in range(n_frames)],
        depth=[f"depth/{i}.png" for i in range(n_frames)],
        t_world_cam=poses,
    )
    held = FrameTable(index=np.array([0, 2]), timestamp_s=np.array([1.0, 2.0]),
                      rgb=["rgb/a.png", "rgb/b.png"], depth=["depth/a.png", ""],
                      t_world_cam=np.array([[0, 0, 0, 0, 0, 0, 1.0], [np.nan] * 7]))
    return MapData(camera=PRESETS["fr1"], orb_config=OrbConfig(n_features=500), frames=frames,
                   feature_offsets=np.arange(0, n + 1, per_frame, dtype=np.int64),
                   features=feats, heldout=held, sequence_dir="/data/seq", sequence_name="seq",
                   max_dt_s=0.015, holdout_every=2, holdout_offset=0, build={"jobs": 2},
                   index_blob=np.arange(10, dtype=np.uint8), index_kind="test",
                   index_params={"a": 1})


STORED = ("keypoints", "keypoints_undist", "descriptors", "points_world")
DERIVED = ("depth_m", "points_cam")  # format version 3 derives them from points_world


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("orb_keypoints", [False, True])
def test_round_trip_every_array_and_attribute(tmp_path, version, orb_keypoints):
    data = _fake_map(orb_keypoints=orb_keypoints)
    path = write_map(tmp_path / "m.h5", data, format_version=version)
    back = read_map(path)
    for name in STORED + DERIVED:
        a, b = getattr(data.features, name), getattr(back.features, name)
        assert a.dtype == b.dtype and a.shape == b.shape
        if version == 3 and name in DERIVED:  # to float32 rounding of the world points
            np.testing.assert_allclose(np.asarray(b), a, rtol=0, atol=2e-6)
        else:
            np.testing.assert_array_equal(np.asarray(b), a)
        # rows, slices, masks and (rows, columns) read the same values
        rows = np.array([7, 0, 14, 3])
        np.testing.assert_array_equal(b[rows], np.asarray(b)[rows])
        np.testing.assert_array_equal(b[2:9], np.asarray(b)[2:9])
        np.testing.assert_array_equal(b[5], np.asarray(b)[5])
        if b.ndim == 2:
            np.testing.assert_array_equal(b[rows, :2], np.asarray(b)[rows, :2])
    for table in ("frames", "heldout"):
        ta, tb = getattr(data, table), getattr(back, table)
        np.testing.assert_array_equal(ta.index, tb.index)
        np.testing.assert_array_equal(ta.timestamp_s, tb.timestamp_s)
        np.testing.assert_array_equal(ta.t_world_cam, tb.t_world_cam)
        assert ta.rgb == tb.rgb and ta.depth == tb.depth
    np.testing.assert_array_equal(back.feature_offsets, data.feature_offsets)
    assert back.camera == data.camera and back.orb_config == data.orb_config
    assert (back.sequence_dir, back.sequence_name, back.max_dt_s) == ("/data/seq", "seq", 0.015)
    assert (back.holdout_every, back.holdout_offset, back.build) == (2, 0, {"jobs": 2})
    assert back.index_kind == "test" and back.index_params == {"a": 1}
    np.testing.assert_array_equal(back.index_blob, data.index_blob)
    assert back.format_version == version
    np.testing.assert_array_equal(back.feature_frame, np.repeat([0, 1, 2], 5))
    if version == 3:
        import h5py

        with h5py.File(path, "r") as h5:  # nothing derivable is stored
            stored = set(h5["features"])
        assert not stored & set(DERIVED)
        assert ("keypoints" in stored) == (not orb_keypoints)


def test_arrays_are_read_only_maps_of_the_file_unless_asked(tmp_path):
    data = _fake_map()
    path = write_map(tmp_path / "m.h5", data, format_version=2)
    mapped, read = read_map(path), read_map(path, mmap=False)
    for name in ("keypoints", "descriptors", "depth_m", "points_world"):
        a, b = getattr(mapped.features, name), getattr(read.features, name)
        assert isinstance(a.base, np.memmap) and not a.flags.writeable
        assert type(a) is np.ndarray and b.flags.writeable and not isinstance(b.base, np.memmap)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, getattr(data.features, name))
    assert isinstance(mapped.index_blob.base, np.memmap)
    np.testing.assert_array_equal(mapped.index_blob, data.index_blob)
    with pytest.raises(ValueError, match="read-only"):
        mapped.features.descriptors[0, 0] = 1
    # format version 3: the stored arrays are checked maps of the file, read-only too
    path3 = write_map(tmp_path / "m3.h5", data)
    m3 = read_map(path3)
    for name in ("keypoints_undist", "points_world", "descriptors"):
        a = getattr(m3.features, name)
        assert isinstance(a.unchecked.base, np.memmap) and not a.unchecked.flags.writeable
        np.testing.assert_array_equal(np.asarray(a), getattr(data.features, name))
    with pytest.raises(ValueError, match="read-only"):
        m3.features.points_world.unchecked[0, 0] = 1


def test_chunked_datasets_are_read_not_mapped(tmp_path):
    import h5py

    from reloc.mapfile.mapdb import _array

    path = tmp_path / "c.h5"
    with h5py.File(path, "w") as h5:
        h5.create_dataset("chunked", data=np.arange(100, dtype=np.float32), chunks=(10,))
        h5.create_dataset("gz", data=np.arange(100, dtype=np.float32), compression="gzip")
        h5.create_dataset("plain", data=np.arange(100, dtype=">f4"))  # big-endian
    with h5py.File(path, "r") as h5:
        for name in ("chunked", "gz", "plain"):
            a = _array(h5, name, path, mmap=True)
            assert not isinstance(a.base, np.memmap)
            np.testing.assert_array_equal(a, np.arange(100))


def test_existing_map_needs_overwrite(tmp_path):
    path = write_map(tmp_path / "m.h5", _fake_map(seed=1))
    with pytest.raises(MapError, match="already exists"):
        write_map(path, _fake_map(seed=2))
    assert read_map(path).features.descriptors[0].tolist() == \
        _fake_map(seed=1).features.descriptors[0].tolist()
    write_map(path, _fake_map(seed=2), overwrite=True)
    assert read_map(path).features.descriptors[0].tolist() == \
        _fake_map(seed=2).features.descriptors[0].tolist()


def test_failure_mid_write_leaves_no_file(tmp_path, monkeypatch):
    import h5py

    calls = {"n": 0}
    real = h5py.Group.create_dataset

    def failing(self, name, *a, **k):
        calls["n"] += 1
        if calls["n"] == 8:
            raise OSError(28, "No space left on device")
        return real(self, name, *a, **k)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    target = tmp_path / "m.h5"
    with pytest.raises(MapError, match="No space left"):
        write_map(target, _fake_map())
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_failure_mid_overwrite_keeps_the_old_map(tmp_path, monkeypatch):
    import h5py

    target = write_map(tmp_path / "m.h5", _fake_map(seed=1))
    before = target.read_bytes()

    def failing(self, name, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    with pytest.raises(KeyboardInterrupt):
        write_map(target, _fake_map(seed=2), overwrite=True)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.h5"]


def test_validate_rejects_inconsistent_arrays(tmp_path):
    data = _fake_map()
    data.features.depth_m = data.features.depth_m[:-1]
    with pytest.raises(MapError, match="depth_m"):
        write_map(tmp_path / "m.h5", data)
    assert not (tmp_path / "m.h5").exists()


def test_seal_hashes_64mib_blocks_and_still_reads_plain_sha256_seals(tmp_path, monkeypatch):
    import hashlib

    from reloc.mapfile import mapdb

    # small blocks, so that a small map has several (and a partial last one)
    monkeypatch.setattr(mapdb, "_HASH_BLOCK", 4096)
    path = write_map(tmp_path / "m.h5", _fake_map(), format_version=2)
    raw = path.read_bytes()
    rest = raw[mapdb.USERBLOCK_SIZE:]
    assert len(rest) > 3 * 4096 and len(rest) % 4096
    blocks = b"".join(hashlib.sha256(rest[i:i + 4096]).digest()
                      for i in range(0, len(rest), 4096))
    header = raw[:mapdb.USERBLOCK_SIZE].rstrip(b"\x00").decode()
    assert header == (f"RELOC-MAP 1\nsha256-blocks-64MiB {hashlib.sha256(blocks).hexdigest()}"
                      f"\nsize {len(rest)}\n")
    read_map(path)
    # a map sealed by an older reloc: plain SHA-256 of the rest of the file
    old = (f"RELOC-MAP 1\nsha256 {hashlib.sha256(rest).hexdigest()}\nsize {len(rest)}\n"
           ).encode().ljust(mapdb.USERBLOCK_SIZE, b"\x00")
    path.write_bytes(old + rest)
    np.testing.assert_array_equal(read_map(path).features.descriptors,
                                  _fake_map().features.descriptors)
    damaged = bytearray(old + rest)
    damaged[-100] ^= 0x01
    path.write_bytes(bytes(damaged))
    with pytest.raises(MapError, match="checksum mismatch"):
        read_map(path)


def _offset_of(path, name):
    import h5py

    with h5py.File(path, "r") as h5:
        return h5[name].id.get_offset(), h5[name].nbytes


def _flip(path, offset):
    raw = bytearray(path.read_bytes())
    raw[offset] ^= 0x10
    path.write_bytes(bytes(raw))


def test_version_3_checks_small_parts_on_open_and_bulk_blocks_on_first_read(tmp_path,
                                                                            monkeypatch):
    from reloc.mapfile import mapdb

    monkeypatch.setattr(mapdb, "EAGER_CHECK_BYTES", 0)  # every map counts as big
    data = _fake_map(n_frames=4, per_frame=3000, orb_keypoints=True)
    path = write_map(tmp_path / "m.h5", data)
    head = path.read_bytes()[:mapdb.USERBLOCK_SIZE_V3].rstrip(b"\x00").decode()
    assert head.startswith("RELOC-MAP 2\nsha256-outside-bulk ") and "\nbulk " in head
    off, nbytes = _offset_of(path, "features/points_world")
    assert nbytes == 12000 * 12 > 2 * mapdb.CHECK_BLOCK_BYTES
    _flip(path, off + mapdb.CHECK_BLOCK_BYTES + 5)  # in block 1 of the world points
    m = read_map(path)  # opens: the small parts are intact
    rows_block0 = np.arange(0, mapdb.CHECK_BLOCK_BYTES // 12)
    np.testing.assert_array_equal(m.features.points_world[rows_block0],
                                  data.features.points_world[rows_block0])
    bad_row = (mapdb.CHECK_BLOCK_BYTES + 5) // 12
    for read in (lambda: m.features.points_world[bad_row],
                 lambda: m.features.points_world[[3, bad_row]],
                 lambda: m.features.depth_m[bad_row - 2:bad_row + 2],
                 lambda: np.asarray(m.features.points_world)):
        with pytest.raises(MapError, match=r"block 1 of /features/points_world fails its "
                                           r"checksum") as exc:
            read()
        assert str(path) in str(exc.value)
    # with the default threshold a small map is checked whole when opened
    monkeypatch.undo()
    with pytest.raises(MapError, match="block 1 of /features/points_world"):
        read_map(path)
    # a flipped byte outside the bulk datasets is caught on open
    path2 = write_map(tmp_path / "m2.h5", data)
    off, _ = _offset_of(path2, "frames/t_world_cam")
    _flip(path2, off + 3)
    with pytest.raises(MapError, match="checksum mismatch"):
        read_map(path2)


def test_version_3_index_scan_checks_the_lists_it_reads(tmp_path, monkeypatch):
    from reloc.mapfile import mapdb
    from reloc.retrieval.index import build_index, load_map_index, store_index

    monkeypatch.setattr(mapdb, "EAGER_CHECK_BYTES", 0)
    data = _fake_map(n_frames=4, per_frame=3000)
    store_index(data, build_index("ivf", data.features.descriptors, nlist=64))
    path = write_map(tmp_path / "m.h5", data)
    queries = data.features.descriptors[:50]
    expect = build_index("ivf", data.features.descriptors, nlist=64).search(queries, 4)
    got = load_map_index(read_map(path)).search(queries, 4)
    for a, b in zip(expect, got, strict=True):
        np.testing.assert_array_equal(a, b)
    off, _ = _offset_of(path, "features/descriptors")
    _flip(path, off + 40)  # the second stored code (list 0)
    index = load_map_index(read_map(path))
    with pytest.raises(MapError, match="block 0 of /features/descriptors fails"):
        index.search(data.features.descriptors, 4)  # every list is probed


def test_block_checksums_compiled_numpy_and_streamed_agree_and_catch_one_bit(kernel_mode):
    from reloc.mapfile import maparrays

    rng = np.random.default_rng(3)
    data = rng.integers(0, 256, 10 * 4096 + 1000, dtype=np.uint8)  # a partial last block
    blocks = np.arange(11)
    sums = maparrays.block_checksums(data, 4096, blocks)
    hasher = maparrays.BlockHasher(4096)
    for lo in range(0, data.size, 3000):  # fed in pieces that straddle blocks
        hasher.update(data[lo:lo + 3000])
    np.testing.assert_array_equal(hasher.digests(), sums)
    kernel_mode("numpy")
    np.testing.assert_array_equal(maparrays.block_checksums(data, 4096, blocks), sums)
    for byte in (0, 5000, 41959):
        for bit in (0, 7):
            flipped = data.copy()
            flipped[byte] ^= 1 << bit
            changed = maparrays.block_checksums(flipped, 4096, blocks) != sums
            assert changed.tolist() == [b == byte // 4096 for b in blocks]
    assert len(set(sums.tolist())) == 11  # the block's number is in its checksum
