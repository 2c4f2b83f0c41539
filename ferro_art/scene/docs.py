"""Generate docs/presets.md from the schema: ``python -m ferro_art.scene.docs``."""
from pathlib import Path

from .schema import REQUIRED, SCHEMA, Key, List, Section
from .load import _allowed


def _rows(sec: Section, prefix: str, out: list):
    for name, spec in sec.keys.items():
        path = f"{prefix}{name}"
        if isinstance(spec, Key):
            default = "**required**" if spec.default is REQUIRED else ("(none)" if spec.default is None else f"`{spec.default!r}`")
            out.append(f"| `{path}` | {_allowed(spec)} | {default} | {spec.doc} |")
        elif isinstance(spec, Section):
            opt = " *(optional section: absent -> the stage is left out)*" if spec.optional else ""
            out.append(f"| **`[{path}]`** | table | | {spec.doc}{opt} |")
            _rows(spec, path + ".", out)
        elif isinstance(spec, List):
            out.append(f"| **`[[{path}]]`** | list of tables (at most {spec.max_len}) | `[]` | {spec.doc} |")
            _rows(spec.item, path + "[i].", out)


def render() -> str:
    rows = ["| key | allowed | default | meaning |", "|---|---|---|---|"]
    _rows(SCHEMA, "", rows)
    return (
        "# Preset reference\n\n"
        "Generated from `ferro_art/scene/schema.py` by `python -m ferro_art.scene.docs`; do not edit by hand.\n\n"
        "A preset is a TOML file describing a scene as data. All values are SI: metres, seconds, kilograms,\n"
        "amperes; magnetic field H in A/m. Loading validates every key: an unknown key (with a suggestion),\n"
        "a wrong type, an out-of-range value, a missing referenced file or an unsupported `version` gives one\n"
        "message naming the file, the key path (e.g. `magnets[0].strength`) and what is allowed, and the\n"
        "CLI exits with status 2. The paper's Table 1 is converted to SI in `ferro_art/scene/paper.py`.\n\n"
        + "\n".join(rows)
        + "\n"
    )


if __name__ == "__main__":  # pragma: no cover
    out = Path(__file__).resolve().parents[2] / "docs" / "presets.md"
    out.write_text(render())
    print(f"wrote {out}")
