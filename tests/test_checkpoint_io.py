
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from flax import struct

from evoctl.io import checkpoint as ck
from evoctl.io.checkpoint import (
    CheckpointError,
    CheckpointManager,
    load_checkpoint,
    read_metadata,
    save_checkpoint,
)


@struct.dataclass
class PGPEState:
    mean: jnp.ndarray
    sigma: jnp.ndarray
    key: jnp.ndarray
    generation: jnp.ndarray


def _groups(seed=0):
    rng = np.random.default_rng(seed)
    params = {
        "params": {
            "Dense_0": {"kernel": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32), "bias": jnp.zeros(4)},
            "Dense_1": {"kernel": jnp.asarray(rng.normal(size=(4, 2)), jnp.float32), "bias": jnp.ones(2)},
        }
    }
    opt = optax.adam(1e-3)
    opt_state = opt.init(params)
    # take a real step so mu/nu/count are non-trivial
    grads = jax.tree_util.tree_map(lambda x: jnp.full_like(x, 0.5), params)
    _, opt_state = opt.update(grads, opt_state, params)
    pgpe = PGPEState(
        mean=jnp.asarray(rng.normal(size=(7,)), jnp.float32),
        sigma=jnp.full((7,), 0.1, jnp.float32),
        key=jax.random.PRNGKey(0),
        generation=jnp.asarray(3, jnp.int32),
    )
    beta = [np.float64(0.125), np.arange(3, dtype=np.uint32)]
    loop = {
        "done": np.bool_(True),
        "flags": np.array([True, False, True]),
        "alpha": np.asarray(0.3, np.float64),
        "steps": 12345,
        "wall": 1.5,
        "nan": np.float32(np.nan),
        "keys": jax.random.split(jax.random.PRNGKey(42), 4),
    }
    return {"ppo": {"params": params, "opt_state": opt_state}, "pgpe": pgpe, "beta": beta, "loop": loop}


META = {
    "config": {"env": "reacher", "ppo": {"lr": 3e-4, "layers": [64, 64]}, "pgpe": {"popsize": 32}},
    "progress": {"section": 2, "phase": "es", "generation": 17, "alpha": 0.25, "env_steps": 10**9, "wall_time": 12.5},
}


def _assert_bit_exact(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        if isinstance(x, (int, float, bool)):
            assert type(x) is type(y) and x == y
            continue
        xa, ya = np.asarray(x), np.asarray(y)
        assert xa.dtype == ya.dtype and xa.shape == ya.shape
        assert xa.tobytes() == ya.tobytes()


def test_round_trip_with_templates_bit_exact(tmp_path):
    groups = _groups()
    path = save_checkpoint(tmp_path / "c.parquet", groups, META)
    assert path.exists()
    loaded, meta = load_checkpoint(path, templates=_groups(seed=1))
    assert meta == META
    _assert_bit_exact(groups, loaded)
    assert isinstance(loaded["pgpe"], PGPEState)
    assert isinstance(loaded["ppo"]["opt_state"][0], optax.ScaleByAdamState)
    assert isinstance(loaded["pgpe"].mean, np.ndarray)
    assert loaded["pgpe"].key.dtype == np.uint32
    assert loaded["loop"]["done"].dtype == np.bool_ and loaded["loop"]["done"].shape == ()
    assert loaded["loop"]["steps"] == 12345 and type(loaded["loop"]["steps"]) is int
    assert np.isnan(loaded["loop"]["nan"])


def test_round_trip_flat_and_schema(tmp_path):
    groups = _groups()
    path = save_checkpoint(tmp_path / "c.parquet", groups, META)
    flat, meta = load_checkpoint(path)
    assert set(flat) == {"ppo", "pgpe", "beta", "loop"}
    assert set(flat["pgpe"]) == {"mean", "sigma", "key", "generation"}
    assert "params/params/Dense_0/kernel" in flat["ppo"]
    assert "opt_state/0/mu/params/Dense_1/bias" in flat["ppo"]
    assert flat["ppo"]["opt_state/0/count"].dtype == np.int32
    assert flat["beta"]["0"].dtype == np.float64 and flat["beta"]["0"].shape == ()
    np.testing.assert_array_equal(flat["pgpe"]["key"], np.asarray(jax.random.PRNGKey(0)))

    t = pq.read_table(path)
    assert t.column_names[:5] == ["group", "path", "dtype", "shape", "data"]
    assert t.schema.field("shape").type == pa.list_(pa.int64())
    assert pa.types.is_binary(t.schema.field("data").type) or pa.types.is_large_binary(t.schema.field("data").type)
    assert t.schema.metadata[b"evoctl.format_version"] == b"1"
    n_leaves = sum(len(jax.tree_util.tree_leaves(g)) for g in groups.values())
    assert t.num_rows == n_leaves
    meta_pq = pq.ParquetFile(path).metadata  # every column chunk zstd (docs/checkpoint-format.md § 1)
    assert {meta_pq.row_group(r).column(c).compression for r in range(meta_pq.num_row_groups)
            for c in range(meta_pq.num_columns)} == {"ZSTD"}


def test_a_snappy_checkpoint_still_loads(tmp_path):
    """Checkpoints written before zstd (pyarrow's default codec, snappy) load to the same arrays."""
    groups = _groups()
    path = save_checkpoint(tmp_path / "c.parquet", groups, META)
    old = tmp_path / "snappy.parquet"
    pq.write_table(pq.read_table(path), old, compression="snappy")
    assert pq.ParquetFile(old).metadata.row_group(0).column(0).compression == "SNAPPY"
    (new_flat, new_meta), (old_flat, old_meta) = load_checkpoint(path), load_checkpoint(old)
    assert new_meta == old_meta and set(new_flat) == set(old_flat)
    for group in new_flat:
        for leaf, value in new_flat[group].items():
            assert value.dtype == old_flat[group][leaf].dtype and value.tobytes() == old_flat[group][leaf].tobytes()


def test_typed_prng_key_and_empty_group(tmp_path):
    k = jax.random.key(7)
    path = save_checkpoint(tmp_path / "k.parquet", {"k": {"key": k}, "empty": {}}, {})
    loaded, _ = load_checkpoint(path, {"k": {"key": jax.random.key(0)}, "empty": {}})
    assert loaded["empty"] == {}
    assert jax.dtypes.issubdtype(loaded["k"]["key"].dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(jax.random.key_data(loaded["k"]["key"]), jax.random.key_data(k))


def test_read_metadata_only(tmp_path):
    path = save_checkpoint(tmp_path / "c.parquet", _groups(), META)
    assert read_metadata(path) == META
    md = read_metadata(path)
    assert md["config"]["ppo"]["layers"] == [64, 64]


def test_metadata_numpy_values_serialised(tmp_path):
    path = save_checkpoint(tmp_path / "c.parquet", {}, {"a": np.float32(0.5), "b": np.arange(2), "p": tmp_path})
    assert read_metadata(path) == {"a": 0.5, "b": [0, 1], "p": str(tmp_path)}


def test_template_mismatch_errors_name_file_and_leaf(tmp_path):
    path = save_checkpoint(tmp_path / "c.parquet", _groups(), META)
    bad = _groups()
    bad["pgpe"] = bad["pgpe"].replace(mean=jnp.zeros((8,), jnp.float32))
    with pytest.raises(CheckpointError, match=r"c\.parquet.*pgpe:'mean'.*shape"):
        load_checkpoint(path, bad)
    bad = _groups()
    bad["pgpe"] = bad["pgpe"].replace(sigma=jnp.zeros((7,), jnp.int32))
    with pytest.raises(CheckpointError, match=r"c\.parquet.*pgpe:'sigma'.*dtype"):
        load_checkpoint(path, bad)
    bad = _groups()
    bad["loop"]["extra"] = np.zeros(2)
    with pytest.raises(CheckpointError, match=r"c\.parquet.*loop:'extra'.*missing"):
        load_checkpoint(path, bad)
    bad = _groups()
    del bad["loop"]["wall"]
    with pytest.raises(CheckpointError, match=r"c\.parquet.*loop:'wall'.*not in the template"):
        load_checkpoint(path, bad)
    with pytest.raises(CheckpointError, match=r"c\.parquet.*group 'nope' missing"):
        load_checkpoint(path, {"nope": {}})


def test_truncated_file(tmp_path):
    path = save_checkpoint(tmp_path / "trunc.parquet", _groups(), META)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="trunc.parquet") as ei:
        load_checkpoint(path)
    assert "\n" not in str(ei.value)
    with pytest.raises(CheckpointError, match="trunc.parquet"):
        read_metadata(path)


def test_zero_byte_and_missing_and_not_parquet(tmp_path):
    z = tmp_path / "zero.parquet"
    z.write_bytes(b"")
    with pytest.raises(CheckpointError, match="zero.parquet.*zero-byte"):
        load_checkpoint(z)
    with pytest.raises(CheckpointError, match="missing.parquet"):
        load_checkpoint(tmp_path / "missing.parquet")
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"definitely not parquet" * 10)
    with pytest.raises(CheckpointError, match="junk.parquet"):
        load_checkpoint(junk)


def test_other_schema_and_version(tmp_path):
    other = tmp_path / "other.parquet"
    pq.write_table(pa.table({"a": [1, 2, 3]}), other)
    with pytest.raises(CheckpointError, match="other.parquet.*format_version"):
        load_checkpoint(other)
    with pytest.raises(CheckpointError, match="other.parquet"):
        read_metadata(other)

    # right version key, wrong columns
    cols = tmp_path / "cols.parquet"
    t = pa.table({"group": ["a"]}).replace_schema_metadata({b"evoctl.format_version": b"1", b"evoctl.metadata": b"{}"})
    pq.write_table(t, cols)
    with pytest.raises(CheckpointError, match="cols.parquet.*missing columns"):
        load_checkpoint(cols)

    # version mismatch
    good = save_checkpoint(tmp_path / "v.parquet", {"g": {"x": np.ones(2)}}, {})
    t = pq.read_table(good)
    md = dict(t.schema.metadata)
    md[b"evoctl.format_version"] = b"99"
    pq.write_table(t.replace_schema_metadata(md), tmp_path / "v2.parquet")
    with pytest.raises(CheckpointError, match="v2.parquet.*'99'"):
        load_checkpoint(tmp_path / "v2.parquet")


def test_corrupt_leaf_bytes_detected(tmp_path):
    good = save_checkpoint(tmp_path / "g.parquet", {"g": {"x": np.arange(4, dtype=np.float32)}}, {})
    t = pq.read_table(good)
    data = t.column("data").to_pylist()
    data[0] = b"\x00" * len(data[0])
    t = t.set_column(t.column_names.index("data"), "data", pa.array(data, t.schema.field("data").type))
    pq.write_table(t, tmp_path / "bad.parquet")
    with pytest.raises(CheckpointError, match="bad.parquet.*g:'x'.*crc32"):
        load_checkpoint(tmp_path / "bad.parquet")


def test_no_pickle_used():
    src = open(ck.__file__).read()
    assert "pickle" not in src.replace("Pickle-free", "")


def test_atomic_write_crash_leaves_old_file(tmp_path, monkeypatch):
    path = tmp_path / "c.parquet"
    save_checkpoint(path, {"g": {"x": np.zeros(3)}}, {"v": 1})
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("simulated crash in os.replace")

    monkeypatch.setattr(ck.os, "replace", boom)
    with pytest.raises(OSError, match="simulated"):
        save_checkpoint(path, {"g": {"x": np.ones(3)}}, {"v": 2})
    with pytest.raises(OSError, match="simulated"):
        save_checkpoint(tmp_path / "new.parquet", {"g": {"x": np.ones(3)}}, {"v": 2})
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert read_metadata(path) == {"v": 1}
    assert not (tmp_path / "new.parquet").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.parquet"]  # temp files cleaned up


def test_atomic_write_crash_mid_parquet_write(tmp_path, monkeypatch):
    path = tmp_path / "c.parquet"

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(ck.pq, "write_table", boom)
    with pytest.raises(RuntimeError):
        save_checkpoint(path, {"g": {"x": np.ones(3)}}, {})
    assert list(tmp_path.iterdir()) == []


def test_manager_keeps_newest_plus_best(tmp_path):
    m = CheckpointManager(tmp_path, keep=2)
    scores = {1: 0.1, 2: 5.0, 3: 0.3, 4: 0.2, 5: None, 6: 0.4}
    for c, s in scores.items():
        m.save(c, {"g": {"x": np.full(2, c, np.float32)}}, {"step": c}, score=s)
    names = [p.name for p in m.list()]
    assert names == ["ckpt-00000002.parquet", "ckpt-00000005.parquet", "ckpt-00000006.parquet"]
    assert m.best().name == "ckpt-00000002.parquet"
    md = read_metadata(m.list()[0])
    assert md["step"] == 2 and md[ck.MANAGER_KEY] == {"counter": 2, "score": 5.0}


def test_manager_latest_valid_falls_back_and_deletes_nothing(tmp_path):
    m = CheckpointManager(tmp_path, keep=3)
    tmpl = {"g": {"x": np.zeros(2, np.float32)}}
    for c in (10, 20, 30):
        m.save(c, {"g": {"x": np.full(2, c, np.float32)}}, {"step": c})
    newest = m.list()[-1]
    raw = newest.read_bytes()
    newest.write_bytes(raw[: len(raw) - 40])  # truncate newest
    (m.dir / "ckpt-00000040.parquet").write_bytes(b"")  # zero-byte newer still
    (m.dir / ".ckpt-00000050.parquet.abc123.tmp").write_bytes(b"partial")  # crash leftover
    (m.dir / "ckpt-00000060.parquet.tmp").write_bytes(b"partial")
    before = sorted(p.name for p in m.dir.iterdir())

    assert [p.name for p in m.list()][-1] == "ckpt-00000040.parquet"
    got, warnings = m.latest_valid(tmpl)
    assert got is not None
    assert got.counter == 20 and got.path.name == "ckpt-00000020.parquet"
    np.testing.assert_array_equal(got.groups["g"]["x"], np.full(2, 20, np.float32))
    assert got.metadata["step"] == 20
    assert len(warnings) == 2
    assert "ckpt-00000040.parquet" in warnings[0] and "ckpt-00000030.parquet" in warnings[1]
    assert all("\n" not in w for w in warnings)
    assert sorted(p.name for p in m.dir.iterdir()) == before

    # pruning on a later save never deletes unreadable files either
    m.save(41, {"g": {"x": np.zeros(2, np.float32)}}, {})
    names = {p.name for p in m.dir.iterdir()}
    assert {"ckpt-00000030.parquet", "ckpt-00000040.parquet"} <= names


def test_manager_latest_valid_empty_and_template_mismatch(tmp_path):
    m = CheckpointManager(tmp_path, keep=2)
    assert m.latest_valid() == (None, [])
    m.save(1, {"g": {"x": np.zeros(2)}}, {})
    got, warnings = m.latest_valid({"g": {"x": np.zeros(3)}})
    assert got is None and len(warnings) == 1 and "shape mismatch" in warnings[0]
    got, warnings = m.latest_valid()
    assert got.groups["g"]["x"].shape == (2,) and warnings == []
