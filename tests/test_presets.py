"""Preset validation: every class of bad input names the file, the key path and what is allowed."""
import copy
import subprocess
import sys
from pathlib import Path

import pytest

import ferro_art
from ferro_art import PresetError, load_preset
from ferro_art.scene import count_fluid_particles
from ferro_art.scene.paper import HEADER, paper_preset, to_toml

ROOT = Path(__file__).resolve().parents[1]

BASE = {
    "version": 1,
    "container": {"size": [0.04, 0.04, 0.04]},
    "fluid": [{"min": [0, 0, 0], "max": [0.04, 0.04, 0.01]}],
    "particles": {"spacing": 0.004},
    "magnets": [{"position": [0.02, 0.02, -0.01], "strength": 10.0}],
}


def bad(path_and_value):
    d = copy.deepcopy(BASE)
    for keys, value in path_and_value:
        cur = d
        for k in keys[:-1]:
            cur = cur[k]
        if value is KeyError:
            del cur[keys[-1]]
        else:
            cur[keys[-1]] = value
    return d


CASES = [
    # (edits, key_path, words that must be in the message)
    ([(("magnets", 0, "strenght"), 3.0)], "magnets[0].strenght", ["unknown key", "did you mean 'strength'"]),
    ([(("particles", "spacing"), "fine")], "particles.spacing", ["expected a number"]),
    ([(("particles", "spacing"), -1.0)], "particles.spacing", ["out of range", ">= 1e-05"]),
    ([(("material",), {"viscosity": 1e9})], "material.viscosity", ["out of range", "<= 10 m^2/s"]),
    ([(("solver",), {"pressure": "sph"})], "solver.pressure", ["not allowed", "'dfsph'"]),
    ([(("container", "size"), [1, 2])], "container.size", ["3 numbers"]),
    ([(("magnets", 0, "strength"), float("nan"))], "magnets[0].strength", ["finite"]),
    ([(("magnets", 0, "position"), KeyError)], "magnets[0].position", ["missing required key"]),
    ([(("version",), 7)], "version", ["unsupported version", "supported: 1"]),
    ([(("inputs",), {"audio": {"file": "no_such_track.wav"}})], "inputs.audio.file", ["file not found"]),
    ([(("fluid", 0, "max"), [0.05, 0.04, 0.01])], "fluid[0]", ["inside the container"]),
    ([(("magnets", 0, "direction"), [0, 0, 0])], "magnets[0].direction", ["zero vector"]),
    ([(("render",), {"width": 641})], "render.width", ["even"]),
    ([(("magnets", 0, "on"), 1)], "magnets[0].on", ["true or false"]),
]


@pytest.mark.parametrize("edits,key_path,words", CASES)
def test_bad_preset_names_key_and_allowed(edits, key_path, words):
    with pytest.raises(PresetError) as e:
        load_preset(bad(edits))
    assert e.value.key_path == key_path
    for w in words:
        assert w in str(e.value), str(e.value)


def test_toml_syntax_error_names_file(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("version = 1\n[container\n")
    with pytest.raises(PresetError) as e:
        load_preset(f)
    assert str(f) in str(e.value) and "TOML syntax error" in str(e.value)


def test_relative_audio_file_resolves_against_preset(tmp_path):
    (tmp_path / "track.wav").write_bytes(b"RIFF")
    d = copy.deepcopy(BASE)
    d["inputs"] = {"audio": {"file": "track.wav"}}
    f = tmp_path / "p.toml"
    f.write_text(to_toml(d))
    s = load_preset(f)
    assert Path(s.inputs.audio.file) == tmp_path / "track.wav"


def test_defaults_and_frozen():
    s = load_preset(BASE)
    assert s.solver.pressure == "dfsph" and s.render is None and s.inputs is None
    with pytest.raises(AttributeError):
        s.solver.cfl = 1.0


def test_commands_take_what_a_preset_leaves_out_from_the_schema():
    """One home for every default (issue 23.4): simulate and render without --fps/--seconds, and a
    preset without [render]/[output], run the schema's fps and seconds (simulate ran 2 s, render 10 s)."""
    import argparse

    from ferro_art.cli import _clip, _rate_and_length
    from ferro_art.scene.schema import SCHEMA

    fps = SCHEMA.keys["render"].keys["fps"].default
    seconds = SCHEMA.keys["output"].keys["seconds"].default
    flags = argparse.Namespace(fps=None, seconds=None, frames=None, out=None, preset="p.toml")
    assert _rate_and_length(flags, load_preset(BASE)) == (fps, seconds)
    assert _clip(flags, load_preset(BASE))[:2] == (fps, round(seconds * fps))
    given = load_preset(dict(BASE, render={"fps": 12.0}, output={"seconds": 3.0}))
    assert _rate_and_length(flags, given) == (12.0, 3.0)
    with pytest.raises(PresetError, match="unknown key 'substeps_max'"):  # never read: gone from the schema
        load_preset(dict(BASE, solver={"substeps_max": 200}))


def test_shipped_presets_load():
    for p in (ROOT / "presets").glob("*.toml"):
        load_preset(p)
    assert count_fluid_particles(load_preset(ROOT / "presets" / "paper_table1.toml")) == 40960


def test_paper_preset_is_generated_from_table1():
    text = (ROOT / "presets" / "paper_table1.toml").read_text()
    assert text == HEADER + to_toml(paper_preset())


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "ferro_art.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=120)


def test_cli_bad_preset_exits_2_without_traceback(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(to_toml(bad([(("magnets", 0, "strenght"), 3.0)])))
    r = _cli("simulate", str(f), "--seconds", "0.01", "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert str(f) in r.stderr and "magnets[0].strenght" in r.stderr and "did you mean 'strength'" in r.stderr


def test_cli_version_and_help():
    r = _cli("--version")
    assert r.returncode == 0 and ferro_art.__version__ in r.stdout
    r = _cli("simulate", "--help")
    assert r.returncode == 0 and "--seconds" in r.stdout


def test_schema_docs_are_current():
    from ferro_art.scene.docs import render

    assert (ROOT / "docs" / "presets.md").read_text() == render(), "run: python -m ferro_art.scene.docs"
