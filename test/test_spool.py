"""Issue 34 (1): the node records each pass for the map (pass_spool), and `tsma map ingest` takes
the spool in by the batch path: the same pass data and profile as `tsma batch` stores."""

import numpy as np
import pytest
from helpers import dip_profile, make_bag

from tsma_ros.cli import main
from tsma_ros.config import make_config
from tsma_ros.io import bag_reader
from tsma_ros.io.spool import SpoolWriter, read_segment
from tsma_ros.live import LiveInference, LiveInput
from tsma_ros.trackmap import batch, service, spool
from tsma_ros.trackmap.passdata import PassData
from tsma_ros.trackmap.store import MapStore


@pytest.fixture(scope="module")
def passes(tmp_path_factory):
    """One drive through the batch path and through the node's core with a spool (no deadline, so
    that the live solve is the replay's), with the carriage's load measured (/vehicle/load)."""
    d = tmp_path_factory.mktemp("spool")
    make_bag(d / "bag", dip_profile(n=90, centre=45.0), noise=0.02, measured_load=(14800.0, 300.0))  # 3 phases
    cfg = make_config({"phases": {"deadline": False}})
    r = batch._infer(str(d / "bag"), cfg, "sleepers", 0, None)
    assert "error" not in r, r
    db_batch = d / "batch.sqlite"
    store = MapStore(db_batch)
    service.ingest(store, "T", "bag-hash", str(d / "bag"), "", r["start_ns"], r["speed"], "sleepers", cfg,
                   r["chainage"], r["k"], r["sd"], refresh=False, data=r["data"])
    store.close()
    data = bag_reader.read_bag(d / "bag")
    dec_i, dec_o = bag_reader.decoder(data.topics["/bogie/imu"]), bag_reader.decoder(data.topics["/odom"])
    events = sorted([(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, 0, m) for m in
                     map(dec_i, data.topics["/bogie/imu"].payloads)]
                    + [(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, 1, m) for m in
                       map(dec_o, data.topics["/odom"].payloads)], key=lambda e: (e[0], e[1]))
    writer = SpoolWriter(d / "spool", cfg, "unit-7", "sleepers", segment_phases=1)
    load = bag_reader.decoder(data.topics["/vehicle/load"])(data.topics["/vehicle/load"].payloads[0])
    writer.measured_load(*load.data)  # as the node's /vehicle/load subscription does
    live = LiveInference(cfg, None, solver="sleepers", backlog=100, degrade_at=0, spool=writer)
    inp = LiveInput()
    for i, (t, kind, m) in enumerate(events):  # fed as it comes, polled every 0.1 s of stamps
        if kind == 0:
            inp.add_imu(t, m.linear_acceleration.z)
        else:
            inp.add_odom(t, m.pose.pose.position.x, m.twist.twist.linear.x)
        if i % 105 == 0:
            live.poll(inp)
    live.poll(inp)
    assert live.wait_idle(600)
    live.stop(inp=inp)
    return d, cfg, db_batch


def _stored(db):
    store = MapStore(db, create=False)
    try:
        (p,) = store.passes("T")
        return PassData.from_blob(store.pass_data(p.id)), np.array(store.estimates(p.id)), p
    finally:
        store.close()


def test_the_spool_is_written_in_segments_atomically(passes):
    d, _, _ = passes
    files = sorted((d / "spool").glob("*.npz"))
    assert len(files) >= 2 and not list((d / "spool").glob(".*"))  # no temporary file left
    heads = [read_segment(f)[0] for f in files]
    assert [h["segment"] for h in heads] == list(range(len(files)))
    assert heads[-1]["final"] and not any(h["final"] for h in heads[:-1])
    assert {h["vehicle_id"] for h in heads} == {"unit-7"}


def test_the_ingest_path_is_the_batch_path(passes, tmp_path):
    d, _, db_batch = passes
    db = tmp_path / "map.sqlite"
    assert main(["map", "ingest", str(d / "spool"), "--map", str(db), "--track-id", "T"]) == 0
    got, rows, rec = _stored(db)
    want, rows_b, rec_b = _stored(db_batch)
    assert rec.vehicle_id == "unit-7"
    assert len(got.runs) == len(want.runs) == 1
    a, b = got.runs[0], want.runs[0]
    assert a.acc.size == b.acc.size and a.t0_ns == b.t0_ns
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_allclose(a.acc, b.acc, rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.chainage, b.chainage, rtol=0, atol=1e-6)
    assert got.noise_sd == pytest.approx(want.noise_sd, rel=1e-6)
    assert want.load is not None and got.load == pytest.approx(want.load, rel=1e-9)  # the measured load
    # the profile: every sleeper the replay gave, to 0.1 % (the solve is the same; CSV rounding)
    assert rows.shape == rows_b.shape
    np.testing.assert_allclose(rows[:, 0], rows_b[:, 0], atol=1e-3)
    np.testing.assert_allclose(rows[:, 1], rows_b[:, 1], rtol=1e-3)
    np.testing.assert_allclose(rows[:, 2], rows_b[:, 2], rtol=1e-3)
    if want.geometry.size:
        np.testing.assert_allclose(got.geometry[:, 1], want.geometry[:, 1], atol=1e-6)
    # idempotent, as batch is
    res, total = spool.ingest([str(d / "spool")], str(db), "T")
    assert (res.ingested, res.already, total) == (0, 1, 1)


def _with_head(src, dst, **change) -> None:
    """A copy of segment src at dst with its head's fields changed."""
    import io
    import json

    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    head = json.loads(bytes(arrays["head"]).decode())
    head.update(change)
    arrays["head"] = np.frombuffer(json.dumps(head).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    dst.write_bytes(buf.getvalue())


def test_a_damaged_spool_is_skipped_with_its_reasons_and_the_rest_goes_in(passes, tmp_path, capsys):
    """A segment cut short, a copy of one in a second folder, and one written under another
    vehicle's config: each skipped with its reason and counted; the pass goes in without them,
    its samples split where they were, and says so."""
    d, _, _ = passes
    files = sorted((d / "spool").glob("*.npz"))
    assert len(files) >= 3
    bad, copy = tmp_path / "bad", tmp_path / "copy"
    bad.mkdir()
    copy.mkdir()
    for f in files:
        (bad / f.name).write_bytes(f.read_bytes())
    # a segment cut short (a disk that failed mid-write; a SIGKILL leaves only the temporary file)
    (bad / files[1].name).write_bytes(files[1].read_bytes()[:100])
    (bad / ".x.00000.npz.tmp").write_bytes(b"half")  # a write the kill interrupted: not a segment
    (copy / files[0].name).write_bytes(files[0].read_bytes())  # the same segment copied twice
    head, _ = read_segment(files[2])
    other = dict(head["config"], vehicle={**head["config"].get("vehicle", {}), "mc": 20000.0})
    _with_head(files[2], copy / files[2].name, config=other)
    db = tmp_path / "map.sqlite"
    code = main(["map", "ingest", str(bad), str(copy), "--map", str(db), "--track-id", "T"])
    out, err = capsys.readouterr()
    assert code == 0 and "Traceback" not in err
    assert "1 ingested" in out and "3 segments skipped" in out
    assert "not a pass spool segment" in err and "a copy of segment 0" in err
    assert "written under another config" in err and "segment(s) 1 missing" in err
    got, _, _ = _stored(db)
    assert len(got.runs) == 2
    assert main(["map", "ingest", str(tmp_path / "nowhere"), "--map", str(db), "--track-id", "T"]) == 2
    assert main(["map", "ingest", str(bad), "--track-id", "T"]) == 2  # no --map
