"""The codes of margins.seg.dcm's structure segments: which SNOMED CT concept a structure's name
stands for, so a navigation system or PACS knows the segment is the facial nerve, not just "a body
structure".

A table matches names to concepts (`segment_codes.yaml` beside this file, every code from DICOM
PS3.16's context groups: as pydicom ships them, or CID 4028 as the standard lists it); a case's
`segment_codes:` file in the same format is merged over it, name by name. Names match ignoring
case and treating '_', '-' and spaces alike. The case's table is validated with the case, before any long work (`case_table`).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from margins.core.exceptions import InputError

from .schema import FieldError, load_yaml, validate

SHIPPED = Path(__file__).with_name("segment_codes.yaml")
_SEPARATORS = re.compile(r"[\s_-]+")
_TEXT = re.compile(r"^[^\\\x00-\x1f]*$")          # DICOM's LO / SH values: no backslash, no control characters


def normalised(name: str) -> str:
    """`name` as the table matches it: lower case, each run of '_', '-' and spaces one '_'."""
    return _SEPARATORS.sub("_", name.strip().lower()).strip("_")


class Code(BaseModel):
    """One coded concept: coding scheme (SCT = SNOMED CT), code value and its meaning."""

    model_config = ConfigDict(extra="forbid")
    scheme: Annotated[str, Field(min_length=1, max_length=16)]
    value: Annotated[str, Field(min_length=1, max_length=64)]
    meaning: Annotated[str, Field(min_length=1, max_length=64)]

    @field_validator("value", mode="before")
    @classmethod
    def _digits(cls, v):
        return str(v) if isinstance(v, int) and not isinstance(v, bool) else v    # `value: 56052001` unquoted

    @field_validator("scheme", "value", "meaning")
    @classmethod
    def _text(cls, v):
        if not _TEXT.match(v):
            raise ValueError("DICOM text takes no backslash and no control character")
        return v

    @model_validator(mode="after")
    def _snomed(self):
        if self.scheme == "SCT" and not re.fullmatch(r"\d{6,18}", self.value):
            raise FieldError(("value",), f"a SNOMED CT (SCT) code is 6 to 18 digits (got {self.value!r})")
        return self

    def triple(self) -> tuple[str, str, str]:
        """(value, scheme, meaning), as pydicom's and highdicom's codes take them."""
        return self.value, self.scheme, self.meaning


ANATOMICAL_STRUCTURE = Code(scheme="SCT", value="91723000", meaning="Anatomical Structure")   # DICOM CID 7150


class Entry(BaseModel):
    """A structure's name and synonyms, the concept they stand for and where that code comes from."""

    model_config = ConfigDict(extra="forbid")
    name: Annotated[str, Field(min_length=1)]
    synonyms: list[Annotated[str, Field(min_length=1)]] = Field(default_factory=list)
    category: Code = ANATOMICAL_STRUCTURE
    type: Code
    source: Annotated[str, Field(min_length=1)]

    def names(self) -> list[str]:
        return [self.name, *self.synonyms]


class CodeTable(BaseModel):
    """A code table file: `codes:`, a list of entries; no two names alike."""

    model_config = ConfigDict(extra="forbid")
    codes: list[Entry]

    @model_validator(mode="after")
    def _distinct(self) -> CodeTable:
        seen: dict[str, str] = {}
        for i, e in enumerate(self.codes):
            for j, n in enumerate(e.names()):
                where = ("codes", i, "name") if j == 0 else ("codes", i, "synonyms", j - 1)
                key = normalised(n)
                if not key:
                    raise FieldError(where, f"a name needs a letter or digit (got {n!r})")
                if key in seen:
                    raise FieldError(where, f"'{n}' is already {seen[key]} (names match ignoring case, '_', '-' "
                                            "and spaces)")
                seen[key] = f"codes[{i}].name" if j == 0 else f"codes[{i}].synonyms[{j - 1}]"
        return self

    def by_name(self) -> dict[str, Entry]:
        return {normalised(n): e for e in self.codes for n in e.names()}


def read_table(path: Path) -> CodeTable:
    """The validated table in `path`; InputError naming the file and the field."""
    return validate(CodeTable, load_yaml(path, "segment code table"), str(path))


def case_table(case_file: Path, value: str | None) -> Path | None:
    """The case's own table (`segment_codes:`, relative to the case file), validated; None without one."""
    if value is None:
        return None
    path = Path(value).expanduser()
    path = path if path.is_absolute() else Path(case_file).parent / path
    if not path.is_file():
        raise InputError(str(case_file), f"segment code table not found: {path}", "segment_codes")
    read_table(path)
    return path


def code_lookup(extra: Path | None = None) -> dict[str, Entry]:
    """Normalised name -> entry: the shipped table with `extra`'s entries merged over it."""
    table = read_table(SHIPPED).by_name()
    return table | (read_table(extra).by_name() if extra is not None else {})
