"""Settings a method does not read are said (summary.json settings_not_used, a note of solve)."""
import json
from dataclasses import replace
from pathlib import Path

from tiltmpc.methods.settings_use import POSE_READ_BY, READ_BY, ignored_settings
from tiltmpc.problem import Settings
from tiltmpc.problem_file import load_problem

EXP2 = Path(__file__).resolve().parent.parent / "problems" / "thesis" / "exp2_roundabout.toml"


def test_a_setting_for_another_method_is_named_with_the_methods_it_applies_to():
    # adversarial report: lateral_weight, segments, mpc_horizon_s and nlp_target_ratio given to a
    # one-channel free form, max_iter to the MPC, quad_nodes anywhere: the default result, no word
    p = load_problem(EXP2)
    p = replace(p, settings=replace(p.settings, lateral_weight=1e-6, mpc_horizon_s=0.5, quad_nodes=4, max_iter=50))
    ff = ignored_settings(p, "freeform")
    assert any(x.startswith("settings.lateral_weight = 1e-06 is not used by the freeform fit: it applies to the "
                            "free form and the MPC of a two-channel or translation problem") for x in ff)
    assert any(x.startswith("settings.mpc_horizon_s = 0.5 is not used by the freeform fit: it applies to mpc") for x in ff)
    assert any("quad_nodes = 4" in x and "no method reads it" in x for x in ff)
    assert not any("max_iter" in x for x in ff)                 # the free form reads it
    assert any(x.startswith("settings.max_iter = 50 is not used by the mpc fit") for x in ignored_settings(p, "mpc"))
    assert not any("mpc_horizon_s" in x for x in ignored_settings(p, "mpc"))
    plain = load_problem(EXP2)
    assert all(ignored_settings(replace(plain, settings=Settings()), m) == [] for m in ("baseline", "nlp", "freeform",
                                                                                      "mpc", "classic"))


def test_every_setting_the_table_names_exists():
    fields = set(Settings.__dataclass_fields__)
    assert set(READ_BY) <= fields and set(POSE_READ_BY) <= fields


def test_solve_writes_and_notes_the_settings_it_did_not_use(tmp_path, capsys):
    from tiltmpc.cli import main
    body = EXP2.read_text().replace("[settings]", "[settings]\nmpc_horizon_s = 1.0", 1)
    assert "mpc_horizon_s = 1.0" in body
    (tmp_path / "p.toml").write_text(body)
    assert main(["solve", str(tmp_path / "p.toml"), "--method", "baseline", "--no-plot", "--out", str(tmp_path / "o")]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert any(x.startswith("settings.mpc_horizon_s = 1.0 is not used by the baseline fit") for x in s["settings_not_used"])
    assert "note: settings.mpc_horizon_s = 1.0 is not used" in capsys.readouterr().err
