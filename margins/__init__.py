"""margin: statistically safe margins around vital anatomy for image-guided robotic surgery.

The public Python API (the command line is a thin layer over it):

    import margins
    result = margins.plan_case("sample_cases/temporal_bone/case.yaml", output="out/demo", force=True)
    print([(p.structure.name, p.result.certified) for p in result.structures])

`plan_case` validates the case and everything it names, checks the output folder and the memory
(`prepare`), grows and certifies every margin (`run_plan`) and writes the outputs
(`write_outputs`); each step is public on its own.

Names are resolved on first use (PEP 562), so `import margins` stays light: a batch worker or an
error source importing `margins.core` does not load the engine, numba or the image libraries.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> module that defines it
_API = {
    "load_case": "margins.case.model", "Case": "margins.case.model", "PreparedCase": "margins.case.model",
    "Structure": "margins.case.model",
    "Settings": "margins.case.settings",
    "prepare": "margins.service", "plan_case": "margins.service",
    "run_plan": "margins.engine.plan", "PlanResult": "margins.engine.plan", "StructurePlan": "margins.engine.plan",
    "StructureResult": "margins.engine.growth", "LevelResult": "margins.engine.growth",
    "Certification": "margins.engine.montecarlo",
    "write_outputs": "margins.outputs.write", "WrittenPlan": "margins.outputs.write",
    "Grid": "margins.core.geometry",
    "InputError": "margins.core.exceptions", "Interrupted": "margins.core.exceptions",
}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'margins' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_API))
