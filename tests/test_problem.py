"""Problem files: loading, unit conversion at the edge, rejection of bad input."""
import math
from pathlib import Path

import pytest

from tiltmpc.errors import ProblemError
from tiltmpc.model.platform_file import load_platform
from tiltmpc.problem_file import load_problem

THESIS = Path(__file__).resolve().parent.parent / "problems" / "thesis"


def test_thesis_problems_load():
    p1 = load_problem(THESIS / "exp1_benchmark.toml")
    assert p1.limits.max_rate == pytest.approx(math.radians(6))
    assert p1.limits.max_accel == pytest.approx(math.radians(100))
    assert p1.reference.segments[0].omega_max == 0.09
    assert p1.signal.duration == pytest.approx(9.0)
    p2 = load_problem(THESIS / "exp2_roundabout.toml")
    assert p2.limits.max_rate == pytest.approx(math.radians(3.5))
    p3 = load_problem(THESIS / "exp3_drift.toml")
    assert len(p3.reference.segments) == 6
    # 50 % downscaling: steady curving in phase A gives 0.5 v^2 / R
    assert max(p3.signal.a) < 0.5 * 2.2 * (50 / 3.6) ** 2 / 50


def test_platform_default_is_thesis():
    g = load_platform()
    assert g.home_length == pytest.approx(0.8132, abs=1e-4)      # thesis_6upu: 20 deg separations, h0 = 0.76 m
    lo, hi = g.tilt_range("roll")
    assert hi == pytest.approx(math.radians(18.5), abs=math.radians(0.1))


BASE = """
name = "t"
[signal]
kind = "roundabout"
[limits]
max_rate_deg_s = 3.0
"""


@pytest.mark.parametrize("extra, match", [
    ("colour = 'red'\n", "unknown top-level key 'colour'; the valid keys of top-level are: axis, "),
    ("[settings]\nspeed = 3\n", "unknown \\[settings\\] key 'speed'"),
    ("[settings]\nmax_iters = 3\n", r"key 'max_iters' \(did you mean 'max_iter'\?\)"),
])
def test_unknown_keys(tmp_path, extra, match):
    p = tmp_path / "p.toml"
    p.write_text(extra + BASE if not extra.startswith("[") else BASE + extra)
    with pytest.raises(ProblemError, match=match):
        load_problem(p)


@pytest.mark.parametrize("body, match", [
    (BASE.replace("3.0", "-3.0"), "max_rate_deg_s = -3.0 deg/s must be a finite number > 0 deg/s"),
    (BASE.replace("3.0", "nan"), "max_rate_deg_s = nan deg/s must be a finite number > 0 deg/s"),
    (BASE.replace("3.0", "inf"), "max_rate_deg_s = inf deg/s must be a finite number > 0 deg/s"),
    (BASE + "[settings]\njerk_weight = -1.0\n", r"settings.jerk_weight = -1.0 \[s\^6 m\^2/s\^4\] must lie in \[0, 1e\+06\]"),
    (BASE + "[settings]\nlongitudinal_weight = 1e200\n", r"settings.longitudinal_weight = 1e\+200 \[-\] must lie in"),
    (BASE + "[settings]\nfinal_tilt_weight = 1e300\n", r"settings.final_tilt_weight = 1e\+300 \[1/rad\^2\] must lie in"),
    (BASE.replace('kind = "roundabout"', 'kind = "roundabout"\nlowpass_hz = 0'), r"low-pass cutoff 0.0 Hz must lie in \(0, 50\) Hz"),
    (BASE.replace('kind = "roundabout"', 'kind = "roundabout"\nrate_hz = 0.5'), r"rate_hz = 0.5 Hz must lie in \[5, 1000\] Hz"),
    ('[signal]\nkind = "speed_event"\ntail_s = -3\n', r"tail_s = -3 s must be >= 0 s \(a duration\)"),
    ('[signal]\nkind = "trapezoid_cue"\nsegments = []\nlead_s = -1.0\n', r"lead_s = -1.0 s must be >= 0 s"),
    (BASE.replace("max_rate_deg_s", "max_rate_rpm"), "unknown \\[limits\\] key 'max_rate_rpm'"),
    (BASE.replace("max_rate_deg_s", "max_rate_deg"), r"key 'max_rate_deg' \(did you mean 'max_rate_deg_s'\?\)"),
    (BASE.replace('kind = "roundabout"', 'kind = "spiral"'), "kind 'spiral' is not one of"),
    (BASE.replace('kind = "roundabout"', 'kind = "roundabout"\nradius_m = -4'), "radius_m = -4"),
    (BASE.replace('kind = "roundabout"', 'kind = "roundabout"\nwheel = 1'), r"unknown \[signal\] key 'wheel'"),
    (BASE.replace('kind = "roundabout"', 'kind = "roundabut"'), r"\(did you mean 'roundabout'\?\)"),
    (BASE.replace('kind = "roundabout"', 'kind = "csv"\npath = "missing.csv"\ncolumn = "a"'),
     "does not exist"),
    ('platform = "nope"\n' + BASE, "platform 'nope' not found"),
    ("name = 1\n[signal", "invalid TOML"),
])
def test_bad_problems(tmp_path, body, match):
    p = tmp_path / "p.toml"
    p.write_text(body)
    with pytest.raises(ProblemError, match=match):
        load_problem(p)


def test_bad_platform_geometry(tmp_path):
    p = tmp_path / "short.toml"
    p.write_text("leg_min_m = 0.9\nleg_max_m = 1.0\n")
    with pytest.raises(ProblemError, match="home leg length 0.8132 m lies outside"):
        load_platform(p)
    p.write_text("top_radius_m = -0.35\n")
    with pytest.raises(ProblemError, match="top_radius = -0.35 must be a positive"):
        load_platform(p)


@pytest.mark.parametrize("body, match", [
    ('[signal]\nkind = "drift"\nspeed_kmh = "fast"\n', "speed_kmh = 'fast' must be a finite number"),
    ('[signal]\nkind = "drift"\nspeed_kmh = 0\n', "values given are unusable|must be"),
    ('[signal]\nkind = "roundabout"\n[settings]\nquad_nodes = "many"\n', "quad_nodes = 'many' must be a whole"),
    ('[signal]\nkind = "roundabout"\n[settings]\nhead_height_m = "x"\n', "head_height_m = 'x' must be a finite"),
    ('[signal]\nkind = "roundabout"\nlowpass_hz = "x"\n', "lowpass_hz = 'x' must be a finite number"),
    ('[signal]\nkind = "roundabout"\n[reference]\nsegments = 5\n', "must be a list of tables"),
    ('[signal]\nkind = "roundabout"\n[reference]\nmeasured = 5\n', r"\[reference\] measured = 5 must be a TOML table"),
    ('limits = 5\n[signal]\nkind = "roundabout"\n', r"\[limits\] = 5 must be a TOML table"),
    ('signal = "x"\n', r"\[signal\] = 'x' must be a TOML table"),
    ('platform = 5\n[signal]\nkind = "roundabout"\n', "must be a platform name or a"),
    ('[signal]\nkind = "roundabout"\n[limits]\nmax_tilt_deg = 20\nmax_tilt_rad = 0.1\n', "gives max_tilt twice"),
    ('[signal]\nkind = "roundabout"\n[settings]\nmpc_horizon_s = -1\n', "mpc_horizon_s = -1.0 s must be a finite time > 0 s"),
    ('[signal]\nkind = "trapezoid_cue"\nsegments = [{T = 1, t_acc = 0.5, t_dec = 0.5, omega = 1}]\n',
     "unknown keys|unusable"),
    ('[signal]\nkind = "roundabout"\n[reference]\nsorce = "x"\n', r"\[reference\] key 'sorce' \(did you mean 'source'\?\)"),
    ('[signal]\nkind = "roundabout"\n[platform]\nhome_height_m = 0.05\n', "cannot assemble at home: joint cone angle"),
    ('[signal]\nkind = "roundabout"\n[platform]\nstroke = 0.3\n', r"unknown \[platform\] key 'stroke' \(did you mean 'stroke_m'\?\)"),
])
def test_bad_values_are_problem_errors(tmp_path, body, match):
    p = tmp_path / "p.toml"
    p.write_text(body)
    with pytest.raises(ProblemError, match=match):
        load_problem(p)


def test_non_utf8_and_oversized_problem_files(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes(b'name = "ok"\n# caf\xe9\n[signal]\nkind = "roundabout"\n')
    with pytest.raises(ProblemError, match="latin1.toml: line 2 is not UTF-8 text"):
        load_problem(p)
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * 1_200_000 + "\n")
    with pytest.raises(ProblemError, match="too large for a problem file"):
        load_problem(big)
    with pytest.raises(ProblemError, match="is not a regular file"):
        load_problem(tmp_path)


def _csv(tmp_path, name, header, rows):
    f = tmp_path / name
    f.write_text(header + "\n" + "\n".join(rows) + "\n")
    return f


def test_csv_signal_keys_time_unit_unit_spelling_and_warnings(tmp_path):
    # 6 s at 100 Hz stamped in ms, lateral in "G" (RaceChrono's spelling), one empty cell
    rows = [f"{10 * i},{0.05 if i > 100 else 0.0}" for i in range(600)]
    rows[300] = "3000,"
    _csv(tmp_path, "s.csv", "t_ms,lat", rows)
    body = '[signal]\nkind = "csv"\npath = "s.csv"\ncolumn = "lat"\nunit = "G"\n'
    p = tmp_path / "p.toml"
    p.write_text(body)
    pr = load_problem(p)          # 't_ms' is found (the only increasing column) and its name says ms
    assert pr.signal.duration == pytest.approx(5.99)
    assert pr.signal.a.max() == pytest.approx(0.05 * 9.80665)
    assert any("in 1 row(s) (line 302)" in w for w in pr.signal.warnings)
    p.write_text(body.replace('path = "s.csv"', 'path = "s.csv"\ntime_column = "t_ms"\ntime_unit = "s"'))
    with pytest.raises(ProblemError, match=r"time_unit = \"ms\""):
        load_problem(p)
    p.write_text(body + "lowpas_hz = 1.0\n")
    with pytest.raises(ProblemError, match=r"unknown \[signal\] key 'lowpas_hz' \(did you mean 'lowpass_hz'\?\); "
                                           r"the valid keys of \[signal\] are: column, format, kind, longitudinal, longitudinal_column, lowpass_hz, "
                                           r"max_gap_s, negate, negate_longitudinal, path, rate_hz, rows_after_header, scale, skip_rows, t_end_s, "
                                           r"t_start_s, time_column, time_unit, unit$"):
        load_problem(p)


def test_problem_on_a_non_csv_file_does_not_echo_it(tmp_path):
    secret = tmp_path / "shadow"
    secret.write_text("root:$6$s3cr3tSalt$hash:19700:0:99999:7:::\n" * 3)
    for fmt in ("generic", "can", "racechrono", "auto"):
        p = tmp_path / "p.toml"
        p.write_text(f'[signal]\nkind = "csv"\nformat = "{fmt}"\npath = "{secret}"\ncolumn = "lat"\n')
        with pytest.raises(ProblemError) as e:
            load_problem(p)
        assert "s3cr3t" not in str(e.value) and str(secret) in str(e.value)


@pytest.mark.parametrize("signal, match", [
    ('kind = "slalom"\ncones = 100000000', r"slalom: .* samples, more than the limit of 4000000"),
    ('kind = "roundabout"\nrate_hz = 1000\nhold_s = 7200.0', "more than the limit"),
    ('kind = "sine_with_dwell"\nrate_hz = 1000\ntail_s = 7200.0', "more than the limit"),
    ('kind = "speed_event"\nspeed_kmh = [[0, 0], [1e7, 100]]', "more than the limit"),
    ('kind = "path"\npieces = [{length_m = 1e9}]', r"path of 1e\+09 m needs 2e\+10 integration steps"),
])
def test_generator_sizes_are_bounded_before_building(tmp_path, signal, match):
    p = tmp_path / "p.toml"
    p.write_text(f"[signal]\n{signal}\n")
    with pytest.raises(ProblemError, match=match):
        load_problem(p)


def test_the_angular_acceleration_cap_is_the_platforms_spec_at_most(tmp_path):
    # a platform's max_angular_accel_deg_s2 is a cap of every fit on it: the default where the problem
    # gives none, and a larger [limits] value is refused (it was validated and then never used)
    from dataclasses import replace

    import numpy as np
    from tiltmpc.problem import Limits, Problem
    from tiltmpc.signals.signal import Signal

    plat = tmp_path / "slow.toml"
    text = (Path(__file__).resolve().parents[1] / "tiltmpc/data/platforms/thesis_6upu.toml").read_text()
    plat.write_text(text.replace("max_angular_accel_deg_s2 = 100.0", "max_angular_accel_deg_s2 = 40.0"))
    p = tmp_path / "p.toml"
    p.write_text(f'platform = "{plat}"\n' + BASE)
    assert math.degrees(load_problem(p).limits.max_accel) == pytest.approx(40.0)
    p.write_text(f'platform = "{plat}"\n' + BASE + "max_accel_deg_s2 = 60.0\n")
    with pytest.raises(ProblemError, match=r"max_accel = 60 deg/s\^2 exceeds the platform .* = 40 deg/s\^2"):
        load_problem(p)
    t = np.linspace(0, 1, 101)
    with pytest.raises(ProblemError, match="exceeds the platform"):
        Problem("x", Signal(t, t), Limits(max_accel=math.radians(200)),
                platform=replace(load_platform(), max_angular_accel=math.radians(100)))


def test_settings_built_in_python_are_checked():
    # quad_nodes 7.5 and end_at_home "no" were accepted, max_iter 2.5 was a TypeError, np.int64 refused
    import numpy as np
    from tiltmpc.problem import Settings
    for kw, match in (({"quad_nodes": 7.5}, "quad_nodes = 7.5 must be a whole number"),
                      ({"max_iter": 2.5}, "max_iter = 2.5 must be a whole number"),
                      ({"segments": True}, "segments = True must be a whole number"),
                      ({"end_at_home": "no"}, "end_at_home = 'no' must be true or false")):
        with pytest.raises(ProblemError, match=match):
            Settings(**kw)
    assert Settings(segments=np.int64(3)).segments == 3 and type(Settings(segments=np.int64(3)).segments) is int


def test_platform_toml_reads_back_to_the_same_platform():
    # what `tiltmpc run --virtual` hands its child: every key, the _deg ones chosen so that
    # radians(degrees) is the stored value bit for bit; names and provenance with quotes and newlines
    import math
    import random
    import tomllib
    from dataclasses import replace
    from tiltmpc.model.platform_file import load_platform, platform_from_dict, platform_toml

    g = load_platform()
    assert platform_from_dict(tomllib.loads(platform_toml(g)), "x") == g
    rng = random.Random(3)
    for _ in range(300):
        h = replace(g, name='lab "7" \u00fc \U0001d6fc \U0001f600', provenance="line 1\nline 2\\ \U0001f600", leg_min_override=g.home_length - 0.07,
                    base_separation=math.radians(rng.uniform(5, 40)), max_angular_accel=math.radians(rng.uniform(20, 300)),
                    max_cone_angle=math.radians(rng.uniform(30, 60)), payload_inertia=(rng.random(), 2.0, 3.5))
        back = platform_from_dict(tomllib.loads(platform_toml(h)), "x")
        # one leg end given: written as both ends (a stroke with one end is refused as ambiguous),
        # the same platform, each figure to the last bit
        assert (back.leg_min, back.leg_max) == (h.leg_min, h.leg_max)
        assert back == replace(h, leg_max_override=h.leg_max, stroke=h.leg_max - h.leg_min)


def test_a_platform_path_is_found_beside_the_problem_file(tmp_path, monkeypatch):
    # new-user report: `platform = "../mylab.toml"` was looked for from the shell's folder while the
    # signal's `path` in the same file is read beside the problem file; both are beside it now
    from tiltmpc.problem_file import load_problem
    lab = tmp_path / "lab"
    (lab / "problems").mkdir(parents=True)
    (lab / "mylab.toml").write_text('name = "mylab"\nhome_height_m = 0.80\n')
    prob = lab / "problems" / "p.toml"
    prob.write_text('platform = "../mylab.toml"\n' + BASE)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert load_problem(prob).platform.name == "mylab"
    monkeypatch.chdir(lab)          # a path that only the current folder has still works
    prob.write_text('platform = "mylab.toml"\n' + BASE)
    assert load_problem(prob).platform.name == "mylab"
    # a batch's cache key reads the same file: editing it recomputes the problem's results
    from tiltmpc.batch.runner import input_hash
    prob.write_text('platform = "../mylab.toml"\n' + BASE)
    before = input_hash(prob, "nlp")
    (lab / "mylab.toml").write_text('name = "mylab"\nhome_height_m = 0.81\n')
    assert input_hash(prob, "nlp") != before
    prob.write_text('platform = "nowhere.toml"\n' + BASE)
    with pytest.raises(ProblemError, match="nowhere.toml"):
        load_problem(prob)


def test_the_readmes_problem_file_example_loads(tmp_path):
    # the annotated example of README "Problem file keys" is a working problem file
    import re
    from pathlib import Path
    from tiltmpc.problem_file import load_problem
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    toml = re.search(r"### Problem file keys\n.*?```toml\n(.*?)```", readme, re.S).group(1)
    (tmp_path / "problems").mkdir()
    (tmp_path / "logs").mkdir()
    (tmp_path / "problems" / "p.toml").write_text(toml)
    (tmp_path / "mylab.toml").write_text('name = "mylab"\nhome_height_m = 0.78\n')
    rows = ["Time,LatAcc,LongAcc", "s,g,g"] + [f"{0.02 * k:.2f},{0.3 * math.sin(0.006 * k):.4f},"
                                              f"{-0.2 * math.sin(0.004 * k):.4f}" for k in range(3000)]
    (tmp_path / "logs" / "lap.csv").write_text("\n".join(rows) + "\n")
    p = load_problem(tmp_path / "problems" / "p.toml")
    assert (p.platform.name, p.signal.duration, p.signal.scale, p.two_channel) == ("mylab", 30.0, 0.5, True)
    assert p.limits.max_rate == pytest.approx(math.radians(6.0)) and p.settings.cue_model == "rigid-body"


def test_a_stroke_and_leg_limits_that_disagree_are_refused():
    # new-user recheck: stroke_m = 0.2 with leg limits 0.35 m apart was accepted and reported as
    # "[0.9500, 1.3000] m (stroke 0.200 m)"
    from tiltmpc.model.platform_file import platform_from_dict, load_platform
    g = load_platform()
    with pytest.raises(ProblemError, match="disagree: give the stroke or the leg limits"):
        platform_from_dict({"stroke_m": 0.2, "leg_min_m": g.home_length - 0.2, "leg_max_m": g.home_length + 0.15},
                           "p.toml", base=g)
    ok = platform_from_dict({"stroke_m": 0.3, "leg_min_m": g.home_length - 0.15, "leg_max_m": g.home_length + 0.15},
                            "p.toml", base=g)
    assert ok.leg_max - ok.leg_min == pytest.approx(0.3)


@pytest.mark.parametrize("name", ['""', '"  "', '"a\\nb"', "3"])
def test_a_blank_or_unprintable_name_is_refused(tmp_path, name):
    # adversarial report: name = "" gave blank labels in results.csv and comparison.md
    from tiltmpc.problem_file import load_problem
    p = tmp_path / "p.toml"
    p.write_text(f'name = {name}\nprovenance = "t"\n[signal]\nkind = "roundabout"\n')
    with pytest.raises(ProblemError, match="must be printable text, not blank"):
        load_problem(p)


@pytest.mark.parametrize("key, value, match", [("mpc_rate_hz", 1.0, r"settings.mpc_rate_hz = 1.0 Hz must lie in \[10, 500\] Hz$"),
                                               ("mpc_predictor_tau_s", 0.0, r"settings.mpc_predictor_tau_s = 0.0 s must be")])
def test_an_mpc_setting_out_of_range_is_named_alone(key, value, match):
    # numeric review: mpc_rate_hz = 1 was refused naming the valid horizon too; tau 0 without its TOML key
    from tiltmpc.problem import Settings
    with pytest.raises(ProblemError, match=match):
        Settings(**{key: value})
