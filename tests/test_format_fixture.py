"""Format stability: a checkpoint written by evoctl 0.1.0 (checkpoint format_version 1), committed under
tests/fixtures/tiny-v1/, must load in every later evoctl through the public path (a run directory holding only
that file: its config comes from the checkpoint's own metadata) and evaluate to the returns stored beside it.
Config keys renamed since are migrated (`evoctl.config.MIGRATIONS`), tested here on the fixture.

Changing the fixture is changing the format promise: a new fixture is added beside this one, never written over it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from evoctl import config
from evoctl.cli import main
from evoctl.config import ConfigError, Config, from_stored, migrate
from evoctl.io.checkpoint import KEY_METADATA, read_metadata
from evoctl.rundir import RunDirError, read_config

FIXTURE = Path(__file__).parent / "fixtures" / "tiny-v1"
EXPECTED = json.loads((FIXTURE / "expected.json").read_text())
CKPT = FIXTURE / EXPECTED["checkpoint"]
# Keys of today's config that the fixture's config lacks, each added after it was written with a default that
# keeps what the fixture's run did (else add a migration to config.MIGRATIONS that writes the old value).
# Keys added since, each with a default that keeps what the fixture's run did: high_level ppo, budget rho_steps
# (budget_pop_size unused), rho_es read only with high_level: pgpe, low_level pgpe (its low_ppo settings read only
# with low_level: ppo, appendix J.1); eval.every and eval.curve_episodes are result-free (the learning curve);
# env_options.tip_radius None scores the fingertip, as before; es.init_center network and es.alpha_step after_es are
# how every run before them started beta_NN and stepped alpha.
ADDED_SINCE_FIXTURE: set[str] = {"high_level", "budget", "budget_pop_size", "eval.every", "eval.curve_episodes",
                                  "es.init_center", "es.alpha_step", "es.obs_norm",
                                  "env_options.tip_radius", "env_options.jacobian", "env_options.solver_iterations",
                                  "env_options.ls_iterations"} | {
    f"rho_es.{k}" for k in ("generations", "pop_size", "rollouts", "center_lr", "std_lr", "init_std", "std_max_change",
                            "chunk")} | {"low_level"} | {f"low_ppo.{k}" for k in config.LowLevelPPOConfig.model_fields}


def run_dir_of(tmp_path: Path, ckpt: Path = CKPT) -> Path:
    """A run directory holding only `ckpt`, under its own name (no config.yaml: the checkpoint's config is read)."""
    d = tmp_path / "run"
    (d / "checkpoints").mkdir(parents=True)
    shutil.copyfile(ckpt, d / "checkpoints" / EXPECTED["checkpoint"])
    return d


def evaluated(run_dir: Path, capsys) -> dict:
    assert main(["eval", str(run_dir), "--episodes", str(EXPECTED["episodes"]), "--json"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def assert_expected_returns(result: dict) -> None:
    got = np.asarray(result["returns"], np.float32)
    want = np.asarray(EXPECTED["returns"], np.float32)
    assert [f"{x:08x}" for x in want.view(np.uint32)] == EXPECTED["returns_float32_hex"]
    if jax.default_backend() != "cpu":
        pytest.skip("the fixture's returns are CPU float32 bits; no tolerance for another backend is measured")
    # Bitwise on the CPU they were measured on (the same bits in every fresh process there); another x86-64 host (an
    # AMD EPYC) gave 3 of the 8 within 2.4e-7 (1.5e-7 relative), on one thread or two and with a fresh compile cache
    # alike: the host's CPU, presumably through the kernels XLA picks for it (not established).
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=0)
    assert result["alpha"] == EXPECTED["alpha"] and result["final_alpha"] == EXPECTED["final_alpha"]


def with_config(tmp_path: Path, edit) -> Path:
    """A copy of the fixture whose metadata config is `edit(config dict)`; the leaves and their CRCs are untouched."""
    table = pq.read_table(CKPT)
    meta = dict(table.schema.metadata)
    md = json.loads(meta[KEY_METADATA])
    edit(md["config"])
    meta[KEY_METADATA] = json.dumps(md, sort_keys=True).encode()
    out = tmp_path / "edited" / EXPECTED["checkpoint"]
    out.parent.mkdir()
    pq.write_table(table.replace_schema_metadata(meta), out)
    return out


def test_the_fixture_is_a_format_1_final_checkpoint():
    md = read_metadata(CKPT)
    assert pq.read_schema(CKPT).metadata[b"evoctl.format_version"] == EXPECTED["format_version"].encode()
    assert md["format"] == "evoctl-run/1" and md["evoctl"] == EXPECTED["written_by"]["evoctl"]
    assert md["progress"]["phase"] == "done" and md["evoctl.checkpoint"]["counter"] == 16
    assert md["config"]["eval"]["seed"] == EXPECTED["eval_seed"]


def test_the_fixture_evaluates_to_its_returns(tmp_path, capsys):
    d = run_dir_of(tmp_path)
    assert not (d / "config.yaml").exists()
    assert read_config(d) == Config.model_validate(read_metadata(CKPT)["config"])
    assert_expected_returns(evaluated(d, capsys))


def test_the_fixture_config_names_every_key():
    """Every key is stored with its value (defaults included), so a default changed later (es.pick: best -> center)
    leaves old runs as they were. A key added later is absent from old configs and takes its default: it must keep
    what old runs did, or get a migration."""

    def flat(data, prefix=""):
        out = set()
        for k, v in data.items():
            out |= flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k}
        return out

    stored = read_metadata(CKPT)["config"]
    today = flat(Config().model_dump(mode="json"))
    assert today - flat(stored) == ADDED_SINCE_FIXTURE, "a key added since the fixture: see ADDED_SINCE_FIXTURE"
    assert stored["es"]["pick"] == "center"


def test_a_renamed_key_is_migrated_on_the_fixture(tmp_path, capsys, monkeypatch):
    """A simulated rename: the fixture's config as if written when es.pop_size was called es.popsize."""

    def old_style(cfg):
        cfg["es"]["popsize"] = cfg["es"].pop("pop_size")

    old = with_config(tmp_path, old_style)
    d = run_dir_of(tmp_path, old)
    with pytest.raises(RunDirError, match=r"ckpt-00000016.parquet: its config does not validate here: es.popsize: "
                       r"unknown key \(did you mean es.pop_size\?\)"):
        read_config(d)  # strict validation alone refuses it, naming the file and the key
    monkeypatch.setattr(config, "MIGRATIONS", [("es.popsize", "es.pop_size")])
    assert read_config(d) == read_config(run_dir_of(tmp_path / "plain"))
    assert_expected_returns(evaluated(d, capsys))


def test_a_reshaped_key_is_migrated_by_its_function(tmp_path, capsys, monkeypatch):
    """A simulated reshape: es.anneal once a bool `es.anneal_alpha` (true = linear); and a key that once did not
    exist, filled in with the old behaviour's value where it is missing."""

    def old_style(cfg):
        cfg["es"]["anneal_alpha"] = cfg["es"].pop("anneal") == "linear"
        del cfg["eval"]["final_alpha"]

    def anneal(value, cfg):
        cfg["es"]["anneal"] = "linear" if value else "none"

    def final_alpha(_, cfg):
        cfg.setdefault("eval", {}).setdefault("final_alpha", "section")

    d = run_dir_of(tmp_path, with_config(tmp_path, old_style))
    monkeypatch.setattr(config, "MIGRATIONS", [("es.anneal_alpha", anneal), (None, final_alpha)])
    assert read_config(d) == read_config(run_dir_of(tmp_path / "plain"))
    assert_expected_returns(evaluated(d, capsys))


def test_migrate_copies_and_refuses_both_names(monkeypatch, tmp_path):
    monkeypatch.setattr(config, "MIGRATIONS", [("es.popsize", "es.pop_size"), ("ppo.width", "ppo.hidden")])
    data = {"es": {"popsize": 8}, "ppo": {"width": 32}}
    assert migrate(data) == {"es": {"pop_size": 8}, "ppo": {"hidden": 32}}
    assert data == {"es": {"popsize": 8}, "ppo": {"width": 32}}  # the caller's dict as it was
    assert migrate({"seed": 3}) == {"seed": 3}  # no old key: nothing to do
    with pytest.raises(ConfigError, match="es.popsize: renamed to es.pop_size, and the config has both"):
        from_stored({"es": {"popsize": 8, "pop_size": 8}})
    # config.yaml of a run directory goes through the same migration
    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"es": {"popsize": 8}, "ppo": {"width": 32}}))
    cfg = read_config(tmp_path)
    assert cfg.es.pop_size == 8 and cfg.ppo.hidden == 32
