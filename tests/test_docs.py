"""The docs site builds with ``mkdocs build --strict``; docs/api.md is generated from docstrings.

Regenerate the API reference after changing a public name or docstring:

    .venv/bin/python tests/test_docs.py
"""

from __future__ import annotations

import importlib
import inspect
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
API = ROOT / "docs" / "api.md"
MODULES = [
    "ccmbrl.envs", "ccmbrl.data", "ccmbrl.models", "ccmbrl.control", "ccmbrl.losses",
    "ccmbrl.training", "ccmbrl.planning", "ccmbrl.agents", "ccmbrl.compare",
    "ccmbrl.evaluation", "ccmbrl.stats", "ccmbrl.report", "ccmbrl.sweep", "ccmbrl.threads",
    "ccmbrl.cli", "ccmbrl.tasks", "ccmbrl.recipes", "ccmbrl.oracle",
    "ccmbrl.demo",
]  # fmt: skip


def public_names(mod) -> list[str]:
    """``__all__``, or the classes and functions the module itself defines."""
    names = getattr(mod, "__all__", None)
    if names is None:
        names = [
            n for n, v in vars(mod).items()
            if not n.startswith("_") and (inspect.isclass(v) or inspect.isfunction(v))
            and getattr(v, "__module__", None) == mod.__name__
        ]  # fmt: skip
    return sorted(names, key=lambda n: (not inspect.isclass(getattr(mod, n)), n.lower()))


def _doc_markdown(obj) -> str:
    doc = inspect.getdoc(obj) or ""
    lines = []
    for line in doc.splitlines():
        m = re.match(r":param (\w+):\s*(.*)", line)
        if m:
            lines.append(f"- `{m.group(1)}`: {m.group(2)}")
        elif line.startswith(":return:"):
            lines.append(f"- returns: {line[len(':return:') :].strip()}")
        elif lines and lines[-1].startswith("- ") and line.startswith("    "):
            lines[-1] += " " + line.strip()  # continuation of a :param: line
        else:
            lines.append(line)
    text = "\n".join(lines)
    return re.sub(r"\n(- `)", r"\n\n\1", text, count=1) if "\n- `" in text else text


def _signature(obj) -> str:
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return "(...)"
    parts, star_done = [], False
    for p in sig.parameters.values():
        if p.kind is p.KEYWORD_ONLY and not star_done:
            parts.append("*")
        star_done = star_done or p.kind in (p.KEYWORD_ONLY, p.VAR_POSITIONAL)
        text = {p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "") + p.name
        if p.annotation is not p.empty:
            ann = (
                p.annotation
                if isinstance(p.annotation, str)
                else inspect.formatannotation(p.annotation)
            )
            text += f": {ann}"
        if p.default is not p.empty:
            text += f" = {p.default!r}"
        parts.append(text)
    ret = sig.return_annotation
    tail = "" if ret is sig.empty or inspect.isclass(obj) or ret in ("None", None) else f" -> {ret}"
    return f"({', '.join(parts)}){tail}"


def render_api() -> str:
    """The API reference as Markdown, from the live modules' docstrings and signatures."""
    out = [
        "# API reference",
        "",
        "Generated from the docstrings by `tests/test_docs.py` (which checks it is current);",
        "regenerate with `.venv/bin/python tests/test_docs.py`.",
        "",
    ]
    for name in MODULES:
        mod = importlib.import_module(name)
        out += [f"## `{name}`", "", (inspect.getdoc(mod) or "").split("\n\n")[0], ""]
        for attr in public_names(mod):
            obj = getattr(mod, attr)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                kind = "class " if inspect.isclass(obj) else ""
                out += [f"### `{attr}`", "", "```python", f"{kind}{attr}{_signature(obj)}", "```"]
                out += ["", _doc_markdown(obj), ""]
                if inspect.isclass(obj):
                    for meth, fn in sorted(vars(obj).items()):
                        if meth.startswith("_") or not (
                            inspect.isfunction(fn) or isinstance(fn, (classmethod, staticmethod))
                        ):
                            continue  # fmt: skip
                        fn = getattr(obj, meth)
                        first = (inspect.getdoc(fn) or "").split("\n\n")[0].replace("\n", " ")
                        out.append(f"- `{meth}{_signature(fn)}`: {first}")
                    out.append("")
            else:
                out += [f"### `{attr}`", "", f"A `{type(obj).__name__}` constant.", ""]
    return "\n".join(out).rstrip() + "\n"


def test_api_reference_is_current():
    assert API.read_text(encoding="utf-8") == render_api(), (
        "docs/api.md is out of date with the docstrings: run `.venv/bin/python tests/test_docs.py`"
    )


def test_every_public_module_is_documented():
    text = API.read_text(encoding="utf-8")
    for name in ("ccmbrl.evaluation", "ccmbrl.sweep", "ccmbrl.cli"):
        mod = importlib.import_module(name)
        for attr in public_names(mod):
            assert f"### `{attr}`" in text, f"{name}.{attr} missing from docs/api.md"


def test_nav_pages_exist():
    import yaml

    cfg = yaml.safe_load((ROOT / "mkdocs.yml").read_text())

    def pages(nav):
        for item in nav:
            for value in item.values():
                yield from pages(value) if isinstance(value, list) else [value]

    missing = [p for p in pages(cfg["nav"]) if not (ROOT / "docs" / p).exists()]
    assert not missing, f"mkdocs.yml lists pages that do not exist: {missing}"


def test_mkdocs_build_strict(tmp_path):
    mkdocs = shutil.which("mkdocs", path=str(Path(sys.executable).parent)) or shutil.which("mkdocs")
    if mkdocs is None:
        pytest.skip("mkdocs is not installed (pip install -e '.[dev]')")
    proc = subprocess.run(
        [mkdocs, "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "site" / "results" / "index.html").exists()
    assert (tmp_path / "site" / "api" / "index.html").exists()


if __name__ == "__main__":
    API.write_text(render_api(), encoding="utf-8")
    print(f"wrote {API}")
