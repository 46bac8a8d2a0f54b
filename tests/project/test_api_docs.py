"""Every public name of `margins` (margins.__all__) documents its parameters numpydoc-style:
a Parameters section naming each parameter (or field), and a Returns section for functions."""

import dataclasses
import inspect
import re

import pytest

import margins

NAMES = [n for n in margins.__all__ if n != "__version__"]


def sections(doc: str) -> dict[str, str]:
    """numpydoc sections of a docstring: heading -> its text."""
    doc = inspect.cleandoc(doc)
    parts = re.split(r"^(\w[\w ]*)\n-{3,}\n", doc, flags=re.M)
    return {parts[i]: parts[i + 1] for i in range(1, len(parts) - 1, 2)}


def documented(section: str) -> set[str]:
    """The names a Parameters section lists (`a, b : type` or `a, b` lines at its left edge)."""
    names = set()
    for line in section.splitlines():
        if line and not line[0].isspace():
            names |= {n.strip() for n in line.split(":")[0].split(",")}
    return names


def parameters(obj) -> list[str]:
    if dataclasses.is_dataclass(obj):
        return [f.name for f in dataclasses.fields(obj)]
    if inspect.isclass(obj) and hasattr(obj, "model_fields"):          # pydantic
        return list(obj.model_fields)
    sig = inspect.signature(obj)
    return [p for p in sig.parameters if p not in ("self",)]


@pytest.mark.parametrize("name", NAMES)
def test_every_public_name_documents_its_parameters(name):
    obj = getattr(margins, name)
    doc = sections(obj.__doc__ or "")
    assert "Parameters" in doc, f"{name}: no Parameters section"
    missing = [p for p in parameters(obj) if p not in documented(doc["Parameters"])]
    assert not missing, f"{name}: parameters not documented: {missing}"
    if inspect.isfunction(obj):
        assert "Returns" in doc and doc["Returns"].strip(), f"{name}: no Returns section"


def test_the_check_sees_an_undocumented_parameter():
    def f(a, b):
        """Do.

        Parameters
        ----------
        a : int
            A.

        Returns
        -------
        int
        """
    assert documented(sections(f.__doc__)["Parameters"]) == {"a"}
    assert [p for p in parameters(f) if p not in documented(sections(f.__doc__)["Parameters"])] == ["b"]
