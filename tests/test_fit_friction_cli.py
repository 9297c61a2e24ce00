"""``texterity fit-friction``: recovery of known parameters from logs made by the friction model itself,
clear errors for logs without object poses or contacts, and one fit per object."""

from __future__ import annotations

import json

import numpy as np
import pytest

from texterity_jax import friction as fr
from texterity_jax import logs
from texterity_jax.apps.cli import main
from texterity_jax.apps.fit_logs import load_fitted
from texterity_jax.errors import InputError
from texterity_jax.objects import ObjectModel
from texterity_jax.sensing.sensor import SensorModel

LENGTHS = (40, 40, 40, 35, 30, 25)
"""Poses per log: different lengths, so the fit pads and masks."""
TRUTH = {"usb": fr.FrictionParams(150.0, 0.5), "allen_key": fr.FrictionParams(80.0, 0.3)}
"""Known parameters per object; both hulls have 6 vertices and the logs the same lengths, so the fit
compiles once for both."""
NOISE = "0.005"
"""``--noise``: the logs are noise-free, so a small residual std lets the data, not the prior, set the fit
(at the default 0.02 the prior pulls a weakly informed ``mu`` by a few percent on these few steps)."""
SENSOR = logs.sensor_to_dict(SensorModel.create(shape=(6, 8)))
"""A small sensor: the logs need masks; the fit never reads them."""


def _write_logs(folder, name: str, seed: int, **drop) -> list[str]:
    """Logs of ``friction.synthetic_data`` (noise-free) for object ``name`` at ``TRUTH[name]``, cut to
    ``LENGTHS`` (a prefix of a rollout is a rollout), saved as log files; ``drop`` names fields to leave out."""
    hull = np.asarray(ObjectModel.builtin(name).hull)
    data, _ = fr.synthetic_data(seed, TRUTH[name], hull, len(LENGTHS), max(LENGTHS))
    paths = []
    for i, t in enumerate(LENGTHS):
        fields = dict(
            timestamps=np.arange(t, dtype=np.float64) * 0.1,
            gripper_poses=np.asarray(data.gripper[i, :t], np.float64),
            object={"name": name},
            sensor=SENSOR,
            floor={"height": 0.0, "normal_angle": float(np.pi / 2)},
            masks=np.zeros((t, 6, 8), bool),
            object_poses=np.asarray(data.object[i, :t], np.float64),
            contacts=np.asarray(data.contact[i, :t], np.float64),
            info={"generator": "friction.synthetic_data", "ratio": TRUTH[name].ratio, "mu": TRUTH[name].mu},
        )
        fields.update(drop)
        paths.append(str(logs.save(logs.Log(**fields), folder / f"{name}_{i}.npz")))
    return paths


@pytest.fixture(scope="module")
def log_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("friction_logs")
    return {name: _write_logs(folder, name, seed) for seed, name in enumerate(TRUTH)}


def _assert_recovers(group, truth: fr.FrictionParams, rtol: float = 0.03):
    for name in ("ratio", "mu"):
        entry, want = group[name], float(getattr(truth, name))
        assert abs(entry["fitted"] / want - 1) < rtol, (name, entry, want)
        assert entry["identified"], (name, entry)
        assert 0 < entry["std"] < 0.15 * want, (name, entry)
    assert group["status"] == "converged"
    assert group["residual_rms"] < 1e-3


def test_recovers_known_parameters_from_a_prior_off_by_two(log_files, tmp_path, capsys):
    out = tmp_path / "friction.json"
    truth = TRUTH["usb"]
    prior_ratio, prior_mu = 2 * truth.ratio, truth.mu / 2
    argv = ["fit-friction", *log_files["usb"], "--out", str(out), "--prior-ratio", str(prior_ratio)]
    assert main([*argv, "--prior-mu", str(prior_mu), "--noise", NOISE]) == 0
    payload = json.loads(out.read_text())
    assert payload["prior"] == {"ratio": prior_ratio, "mu": prior_mu}
    assert payload["fit_options"] == {"noise": float(NOISE)}
    (group,) = payload["groups"]
    assert group["object"] == "usb" and group["n_logs"] == len(LENGTHS)
    assert group["logs"] == log_files["usb"]
    assert group["logged_steps"] == sum(t - 1 for t in LENGTHS)
    assert 0 < group["fitted_steps"] <= group["logged_steps"]
    assert group["ratio"]["prior"] == prior_ratio and group["mu"]["prior"] == prior_mu
    _assert_recovers(group, truth)
    assert group["iterations"] > 0 and np.isfinite(group["final_loss"])
    printed = capsys.readouterr().out
    assert "ratio (1/m)" in printed and "identified" in printed and f"wrote {out}" in printed
    assert not list(tmp_path.glob(".friction.json.*"))  # atomic write leaves no temp file


@pytest.mark.parametrize("field", ["object_poses", "contacts"])
def test_log_without_poses_or_contacts_is_named(tmp_path, log_files, field, capsys):
    bad = _write_logs(tmp_path, "usb", 0, **{field: None})[2]
    out = tmp_path / "friction.json"
    assert main(["fit-friction", log_files["usb"][0], bad, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"texterity fit-friction: error: log file '{bad}' lacks the field '{field}'")
    assert err.count("\n") == 1
    assert not out.exists()


def test_bad_prior_is_refused(log_files, tmp_path, capsys):
    assert main(["fit-friction", *log_files["usb"], "--out", str(tmp_path / "f.json"), "--prior-mu", "-0.5"]) == 2
    assert capsys.readouterr().err == "texterity fit-friction: error: --prior-mu must be a positive number, got -0.5\n"


def test_two_objects_are_fitted_separately(log_files, tmp_path):
    """Logs of two objects, interleaved: one group per object in order of first appearance, each with its
    own hull and its own recovered parameters (150 / 0.5 and 80 / 0.3 from the same default prior)."""
    out = tmp_path / "friction.json"
    mixed = [p for pair in zip(log_files["allen_key"], log_files["usb"], strict=True) for p in pair]
    assert main(["fit-friction", *mixed, "--out", str(out), "--noise", NOISE]) == 0
    payload = json.loads(out.read_text())
    assert [g["object"] for g in payload["groups"]] == ["allen_key", "usb"]
    for group in payload["groups"]:
        assert group["logs"] == log_files[group["object"]]
        assert group["object_ref"] == {"name": group["object"]}
        assert group["floor"] == {"height": 0.0, "normal_angle": pytest.approx(np.pi / 2)}
        _assert_recovers(group, TRUTH[group["object"]])
    # fit -> use: the file gives each object's fitted parameters to --friction
    for name in TRUTH:
        fitted = load_fitted(out, name)
        group = next(g for g in payload["groups"] if g["object"] == name)
        assert (fitted.ratio, fitted.mu) == (group["ratio"]["fitted"], group["mu"]["fitted"])
    with pytest.raises(InputError, match="several groups of object None"):
        load_fitted(out)
    with pytest.raises(InputError, match="no group of object 'pin'"):
        load_fitted(out, "pin")


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "no such file"),
        ("{", "not a readable JSON file"),
        ('{"groups": []}', "expected the output of texterity fit-friction"),
        ('{"groups": [{"object": "usb", "ratio": {"fitted": -1.0}, "mu": {"fitted": 0.5}}]}', "must be positive"),
        ('{"groups": [{"object": "usb", "ratio": {}}]}', "lacks ratio.fitted"),
    ],
)
def test_friction_file_errors_name_the_file(tmp_path, content, message):
    path = tmp_path / "fit.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(InputError, match=message):
        load_fitted(path, "usb")
    with pytest.raises(InputError, match="is a directory"):
        load_fitted(tmp_path, "usb")


def test_estimate_refuses_friction_without_the_continuous_stage(log_files, tmp_path, capsys):
    args = ["estimate", log_files["usb"][0], "--friction", str(tmp_path / "f.json"), "--out", str(tmp_path / "e.json")]
    assert main(args) == 2
    assert "--friction: the friction prior is used by --stage continuous only" in capsys.readouterr().err
