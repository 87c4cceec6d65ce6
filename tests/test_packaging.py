"""constraints.txt pins every package pyproject.toml asks for (and the test extra), once, with ==,
at a version its lower bound admits; pyproject itself never names it (a plain install ignores it)."""
import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _name(req: str) -> str:
    return re.split(r"[<>=!~\[; ]", req, maxsplit=1)[0].lower().replace("_", "-")


def _version(v: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", v)[:3])


def test_constraints_pin_every_requirement():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = meta["dependencies"] + meta["optional-dependencies"]["test"]
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, version = line.partition("==")
            assert version and _name(name) not in pins, line
            pins[_name(name)] = version.strip()
    for req in reqs:
        name = _name(req)
        assert name in pins, f"constraints.txt does not pin {name}"
        low = re.search(r">=\s*([\w.]+)", req)
        if low:
            assert _version(pins[name]) >= _version(low.group(1)), (req, pins[name])
    assert "constraints" not in (ROOT / "pyproject.toml").read_text()
    assert "-c constraints.txt" in (ROOT / "Makefile").read_text()
