"""The package metadata: what `pip install` reads from pyproject.toml."""

from __future__ import annotations

import tomllib
from pathlib import Path

from packaging.licenses import canonicalize_license_expression
from packaging.requirements import Requirement
from packaging.version import Version

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def test_license_is_an_spdx_expression_that_the_build_backend_reads() -> None:
    meta = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))
    lic = meta["project"]["license"]
    # a table ({text = ...}) is deprecated by setuptools and printed as a banner at install
    assert isinstance(lic, str)
    assert canonicalize_license_expression(lic) == lic
    # setuptools reads SPDX strings from 77 on
    (backend,) = [Requirement(r) for r in meta["build-system"]["requires"]]
    assert backend.name == "setuptools"
    assert not backend.specifier.contains(Version("76.9")) and backend.specifier.contains("77")


ROOT = PYPROJECT.parent


def test_readme_documents_the_demo_options_the_airflow_switch_and_every_package() -> None:
    import typer.main

    from scpipeline.app.cli import app

    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    demo = typer.main.get_command(app).commands["demo"]  # type: ignore[attr-defined]
    for opt in demo.params:
        assert any(f"{name} " in readme for name in opt.opts), opt.opts
    assert "SCPIPE_SKIP_AIRFLOW" in readme
    assert "SCPIPE_SKIP_AIRFLOW" in (ROOT / "Makefile").read_text(encoding="utf-8")
    layout = readme.split("## Layout", 1)[1]
    for pkg in sorted((ROOT / "scpipeline").iterdir()):
        if pkg.is_dir() and (pkg / "__init__.py").exists():
            assert f"scpipeline/{pkg.name}" in layout, pkg.name
    assert (ROOT / "docs" / "performance.md").is_file()
    assert "rollouts/s" not in readme  # the figures live in docs/performance.md
