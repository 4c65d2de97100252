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
