"""The documentation stays honest: every python block of the README and of the guide pages runs,
every public name has a docstring and appears in the API reference, and the site builds strictly.

A code block is a fenced block marked ``python``; blocks marked ``text`` or ``bash`` are not run.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import pathlib
import os
import pkgutil
import re
import subprocess
import sys
import types

import pytest

import rovercore

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
RUN_PAGES = [ROOT / "README.md", DOCS / "getting_started.md", *sorted((DOCS / "guide").glob("*.md"))]
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)
DIRECTIVE = re.compile(r"^::: (\S+)\n((?:[ ]{4}.*\n)*)", re.M)


def _blocks():
    for page in RUN_PAGES:
        for i, code in enumerate(BLOCK.findall(page.read_text())):
            yield pytest.param(page, code, id=f"{page.relative_to(ROOT)}[{i}]")


def test_the_pages_that_run_have_code():
    assert (ROOT / "README.md").exists() and (DOCS / "guide").is_dir()
    counted = {page.name: len(BLOCK.findall(page.read_text())) for page in RUN_PAGES}
    assert counted["README.md"] >= 1, "the README's example must be a ```python block (it runs in the tests)"
    assert sum(counted.values()) >= 5, counted


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines; move detail to docs/ (at most 150)"


def test_readme_links_resolve():
    # the README is read on its own (not built by mkdocs, which checks the site's links)
    text = (ROOT / "README.md").read_text()
    targets = [t for t in re.findall(r"\]\(([^)#\s]+)", text) if "://" not in t]
    missing = [t for t in targets if not (ROOT / t).exists()]
    assert targets and not missing, f"README.md links to files that do not exist: {missing}"


@pytest.mark.parametrize("page, code", list(_blocks()))
def test_code_block_runs(page, code, tmp_path, monkeypatch):
    # a block that saves files writes them into a temporary folder, never into the checkout; it
    # runs as a module of its own (dataclasses look their module up in sys.modules)
    monkeypatch.chdir(tmp_path)
    module = types.ModuleType("rovercore_docs_block")
    monkeypatch.setitem(sys.modules, module.__name__, module)
    exec(compile(code, str(page), "exec"), module.__dict__)


# ------------------------------------------------------------------ the public names


def _public_modules() -> list[str]:
    names = ["rovercore"]
    for info in pkgutil.walk_packages(rovercore.__path__, "rovercore."):
        if not any(part.startswith("_") for part in info.name.split(".")[1:]):
            names.append(info.name)
    return sorted(names)


PUBLIC_MODULES = _public_modules()


def _public_names():
    """(module name, name, object) for every name in the ``__all__`` of a public module."""
    out = []
    for name in PUBLIC_MODULES:
        module = importlib.import_module(name)
        for public in getattr(module, "__all__", ()):
            if not (public.startswith("__") and public.endswith("__")):
                out.append((name, public, getattr(module, public)))
    return out


def _own_docstring(obj) -> str | None:
    """The docstring written for ``obj`` itself: not inherited, not a dataclass's generated
    signature line."""
    if inspect.isclass(obj):
        doc = obj.__dict__.get("__doc__")
        if doc and dataclasses.is_dataclass(obj) and re.fullmatch(rf"{re.escape(obj.__name__)}\(.*\)", doc.strip(), re.S):
            return None
        return doc
    return getattr(obj, "__doc__", None)


def _attribute_docstrings():
    """Docstrings of module-level constants (a string right after the assignment), read by griffe
    as mkdocstrings does; None when griffe is not installed."""
    try:
        import griffe  # deferred: griffe comes with the docs extra, only this check needs it
    except ImportError:
        return None
    return griffe.load("rovercore", search_paths=[str(ROOT / "src")], resolve_aliases=False)


def test_every_public_name_has_a_docstring():
    package = _attribute_docstrings()
    missing = []
    for module, name, obj in _public_names():
        if inspect.ismodule(obj) or inspect.isclass(obj) or inspect.isroutine(obj) or callable(obj):
            doc = _own_docstring(obj)
        elif package is None:
            continue
        else:
            try:
                member = package[".".join((module.split(".") + [name])[1:])]
                target = member.final_target if member.is_alias else member
                doc = target.docstring.value if target.docstring else None
            except Exception:  # noqa: BLE001 - an unresolvable alias has no docstring to show
                doc = None
        if not doc or not doc.strip():
            missing.append(f"{module}.{name}")
    assert not missing, ("public names without a docstring (a constant's docstring is a string literal on "
                         "the line after it):\n  " + "\n  ".join(missing))


def _directives():
    """(target, members) for every ``::: target`` of the API pages; members None (all of
    ``__all__``), False (the heading alone) or a list of names."""
    out = []
    for page in sorted((DOCS / "api").glob("*.md")):
        for target, options in DIRECTIVE.findall(page.read_text()):
            members = None
            found = re.search(r"members:\s*(.+)", options)
            if found:
                value = found.group(1).strip()
                members = False if value == "false" else [m.strip() for m in value.strip("[]").split(",")]
            out.append((target, members))
    return out


def _rendered():
    """The modules whose pages exist and the ids of every object the API pages render."""
    modules, objects = set(), set()
    for target, members in _directives():
        try:
            module = importlib.import_module(target)
        except ModuleNotFoundError:
            parent, attr = target.rsplit(".", 1)
            objects.add(id(getattr(importlib.import_module(parent), attr)))
            continue
        modules.add(module.__name__)
        if members is False:
            continue
        names = members if members is not None else getattr(module, "__all__", ())
        objects.update(id(getattr(module, n)) for n in names)
    return modules, objects


def test_every_public_module_has_a_reference_entry():
    # a module has its own entry, or every name of its __all__ is rendered elsewhere (a package
    # that re-exports its modules' names documents them at the package)
    modules, objects = _rendered()
    missing = []
    for name in PUBLIC_MODULES:
        module = importlib.import_module(name)
        names = getattr(module, "__all__", None)
        by_package = bool(names) and all(id(getattr(module, n)) in objects for n in names)
        if name not in modules and not by_package:
            missing.append(name)
    assert not missing, ("public modules without a ::: entry in docs/api/*.md:\n  " + "\n  ".join(missing))


def test_every_public_name_appears_in_the_reference():
    modules, objects = _rendered()
    missing = [f"{module}.{name}" for module, name, obj in _public_names()
               if id(obj) not in objects and not (inspect.ismodule(obj) and obj.__name__ in modules)]
    assert not missing, ("public names that no API page renders (add them to their module's __all__ and "
                         "the module to docs/api/*.md):\n  " + "\n  ".join(missing))


def test_the_site_builds_strictly(tmp_path):
    pytest.importorskip("mkdocs", reason="mkdocs is not installed: pip install -e '.[docs]'")
    pytest.importorskip("mkdocstrings", reason="mkdocstrings is not installed: pip install -e '.[docs]'")
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
                          cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert done.returncode == 0, f"mkdocs build --strict failed:\n{done.stdout}\n{done.stderr}"
    assert (tmp_path / "site" / "api" / "index.html").exists()
