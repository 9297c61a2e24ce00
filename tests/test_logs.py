import json
import zipfile

import numpy as np
import pytest

from texterity_jax import logs
from texterity_jax.logs import Log, LogError
from texterity_jax.sensing.sensor import SensorModel


def _log(T=5, rows=6, cols=8, **over):
    rng = np.random.default_rng(0)
    fields = dict(
        timestamps=np.arange(T, dtype=np.float64) * 0.1,
        gripper_poses=rng.normal(size=(T, 3)) * 0.01,
        object={"name": "pin"},
        sensor=logs.sensor_to_dict(SensorModel.create(shape=(rows, cols))),
        floor={"height": 0.0, "normal_angle": float(np.pi / 2)},
        masks=rng.random((T, rows, cols)) > 0.5,
        object_poses=rng.normal(size=(T, 3)) * 0.01,
        contacts=rng.normal(size=(T, 2)) * 0.01,
    )
    fields.update(over)
    return Log(**fields)


def test_round_trip_is_exact(tmp_path):
    log = _log(rgb=np.zeros((5, 6, 8, 3), np.uint8), rgb_reference=np.full((6, 8, 3), 7, np.uint8))
    path = logs.save(log, tmp_path / "ep.npz")
    back = logs.load(path)
    for k in ("timestamps", "gripper_poses", "masks", "object_poses", "contacts", "rgb", "rgb_reference"):
        np.testing.assert_array_equal(getattr(back, k), getattr(log, k))
    assert back.object == log.object and back.floor == log.floor
    sensor = back.sensor_model()
    assert sensor.shape == (6, 8)
    assert float(sensor.pad_width) == pytest.approx(float(SensorModel.create().pad_width))
    assert back.object_model().name == "pin"
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves nothing behind


@pytest.mark.parametrize(
    ("over", "message"),
    [
        ({"gripper_poses": np.zeros((4, 3))}, r"'gripper_poses' has shape \(4, 3\), expected \(5, 3\)"),
        ({"gripper_poses": np.full((5, 3), np.nan)}, "'gripper_poses' contains NaN"),
        ({"timestamps": np.zeros(5)}, "'timestamps' must be strictly increasing"),
        ({"timestamps": np.zeros(0)}, r"'gripper_poses' has shape|'timestamps' is empty"),
        ({"masks": None}, "neither 'rgb' frames nor 'masks'"),
        ({"masks": np.zeros((5, 6, 8), np.uint8)}, "'masks' has dtype uint8, expected bool"),
        ({"masks": np.zeros((5, 3, 4), bool)}, r"'masks' has shape \(5, 3, 4\), expected \(5, 6, 8\)"),
        ({"rgb": np.zeros((5, 6, 8, 3), np.uint8)}, "'rgb_reference'.*required"),
        ({"object": {"file": "x"}}, "field 'object'"),
        ({"floor": {"height": 0.0}}, r"floor.normal_angle"),
        ({"contacts": np.zeros((5, 3))}, r"'contacts' has shape \(5, 3\), expected \(5, 2\)"),
    ],
)
def test_validation_names_the_field(tmp_path, over, message):
    with pytest.raises(LogError, match=message):
        logs.save(_log(**over), tmp_path / "bad.npz")
    assert not (tmp_path / "bad.npz").exists()


def test_truncated_wrong_version_and_foreign_files(tmp_path):
    path = logs.save(_log(), tmp_path / "ep.npz")
    data = path.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogError, match="truncated or corrupt"):
        logs.load(cut)
    with pytest.raises(LogError, match="does not exist"):
        logs.load(tmp_path / "missing.npz")
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, a=np.zeros(3))
    with pytest.raises(LogError, match="not a texterity log"):
        logs.load(foreign)
    with np.load(path) as d:
        entries = {k: d[k] for k in d.files}
    newer = tmp_path / "v2.npz"
    np.savez(newer, **{**entries, "version": np.array(2)})
    with pytest.raises(LogError, match="version 2, this library reads 1 .*newer"):
        logs.load(newer)
    no_meta = tmp_path / "nometa.npz"
    np.savez(no_meta, **{**entries, "meta": np.array(json.dumps({"object": {"name": "pin"}}))})
    with pytest.raises(LogError, match="lacks sensor, floor"):
        logs.load(no_meta)
    assert zipfile.is_zipfile(path)


def test_bad_sensor_parameters_are_reported():
    log = _log(sensor={"shape": [6, 8], "penetration_depth": -1.0})
    with pytest.raises(LogError, match="penetration_depth"):
        log.sensor_model()
