"""Parameter sweeps: plan a grid of variants of one case through the batch executor.

A parameter is ``<source name or type>.<key>=v1,v2,...`` (a source of the case's error budget,
addressed by its `name`, else by its `type`; the key may be dotted for nested keys) or
``simulation.<key>=v1,v2,...``. Values are YAML scalars or flow lists (``[0.1, 0.1, 0.3]``;
commas inside brackets do not split). The grid is the product of every parameter's values, the
first parameter varying slowest. Each variant is written as a derived case file in
``<root>/variants/`` (absolute paths to the images and budget files, the modified budget inline,
no `output`), planned into ``<root>/<variant>/`` with the batch's worker function (so a sweep is
resumable exactly like a batch), and tabulated in ``sweep.csv`` / ``sweep.json`` with a plot
``sweep.png``.
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

import errormodels
from margins import __version__
from margins.case.budget import read_budget_data
from margins.case.model import load_case
from margins.case.schema import load_yaml, validate
from margins.case.settings import Settings
from margins.core.exceptions import InputError

from .batch import check_root, exit_code, safe_name, table_rows, write_json, write_table
from .executors import describe_executor, parse_scheduler, run_tasks
from .tasks import STATUSES, Task, check_overrides

SOURCE = "{param:sets}"          # the errors name the option (InputError.located)


@dataclass
class Param:
    text: str                 # "<selector>.<key>" as given
    selector: str             # "simulation", or a source's name or type
    key: tuple                # key path inside the source / simulation mapping
    values: list
    source_index: int | None = None   # index in the budget's sources (None: simulation)


@dataclass
class Variant:
    name: str
    values: dict              # param text -> value
    data: dict                # the derived case mapping
    path: Path | None = None
    extra: dict = field(default_factory=dict)


def split_values(text: str) -> list[str]:
    """Split at commas outside brackets / braces / quotes."""
    parts, depth, quote, cur = [], 0, None, ""
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
            continue
        cur += ch
    parts.append(cur)
    return [p.strip() for p in parts]


def parse_set(text: str) -> Param:
    """Parse one --set: '<selector>.<key>=v1,v2,...' (selector resolved later)."""
    lhs, eq, rhs = text.partition("=")
    lhs = lhs.strip()
    if not eq or not lhs or "." not in lhs.strip("."):
        raise InputError(SOURCE, f"'{text}': use <source name or type>.<key>=v1,v2,... "
                                 "or simulation.<key>=v1,v2,...")
    raw = split_values(rhs)
    if not rhs.strip() or any(v == "" for v in raw):
        raise InputError(SOURCE, f"'{text}': give one or more comma-separated values")
    values = []
    for v in raw:
        try:
            values.append(yaml.safe_load(v))
        except yaml.YAMLError:
            raise InputError(SOURCE, f"'{text}': cannot read value '{v}'") from None
    return Param(lhs, "", (), values)


def resolve(param: Param, sources: list) -> Param:
    """Bind the parameter to `simulation` or to one budget source (by name, else by type)."""
    text = param.text
    if text.startswith("simulation."):
        param.selector, param.key = "simulation", tuple(text[len("simulation."):].split("."))
        return _check_key(param)
    named = [(i, s["name"]) for i, s in enumerate(sources)
             if isinstance(s, dict) and isinstance(s.get("name"), str) and text.startswith(s["name"] + ".")]
    if named:
        i, name = max(named, key=lambda t: len(t[1]))
        param.selector, param.source_index = name, i
        param.key = tuple(text[len(name) + 1:].split("."))
        return _check_key(param)
    kind = text.split(".", 1)[0]
    typed = [i for i, s in enumerate(sources) if isinstance(s, dict) and s.get("type") == kind]
    if len(typed) > 1:
        names = [sources[i].get("name") or "(unnamed)" for i in typed]
        raise InputError(SOURCE, f"'{text}': {len(typed)} sources have type '{kind}' ({', '.join(names)}); "
                                 "address one by its name (give it a `name:` in the budget)")
    if not typed:
        known = [s.get("name") for s in sources if isinstance(s, dict) and s.get("name")] + \
                sorted({s.get("type") for s in sources if isinstance(s, dict) and s.get("type")})
        raise InputError(SOURCE, f"'{text}': no error source named or of type '{kind}' in the budget "
                                 f"(sources: {', '.join(map(str, known))}; or use simulation.<key>)")
    param.selector, param.source_index = kind, typed[0]
    param.key = tuple(text.split(".", 1)[1].split("."))
    return _check_key(param)


def _check_key(param: Param) -> Param:
    if not param.key or any(not k for k in param.key):
        raise InputError(SOURCE, f"'{param.text}': missing key after '{param.selector}.'")
    if param.source_index is not None and param.key[0] in ("type",):
        raise InputError(SOURCE, f"'{param.text}': the source's type cannot be swept")
    return param


def _put(mapping: dict, key: tuple, value) -> None:
    cur = mapping
    for k in key[:-1]:
        if not isinstance(cur.get(k), dict):
            cur[k] = {}
        cur = cur[k]
    cur[key[-1]] = copy.deepcopy(value)


def _absolute(value, base: Path):
    """Strings naming an existing file or folder relative to `base` become absolute paths."""
    if isinstance(value, dict):
        return {k: _absolute(v, base) for k, v in value.items()}
    if isinstance(value, list):
        return [_absolute(v, base) for v in value]
    if isinstance(value, str) and value and len(value) < 4096:
        p = Path(value).expanduser()
        if not p.is_absolute():
            q = base / p
            try:
                if q.exists():
                    return str(q.resolve())
            except OSError:
                pass
    return value


def value_text(v) -> str:
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def variant_name(base: str, values: dict) -> str:
    parts = [f"{k}-{value_text(v)}" for k, v in values.items()]
    return safe_name(base + "--" + "--".join(parts))


def derive(case_path: Path, params: list[Param], trials=None, seed=None) -> list[Variant]:
    """Validate the base case and the parameters; the grid of derived case mappings."""
    case_path = Path(case_path).expanduser().resolve()
    case = load_case(case_path)               # the base case must be valid (reads its images once)
    data = load_yaml(case_path, "case file")
    base = case_path.parent
    budget, _, budget_base, _ = read_budget_data(case.spec.errors, case_path)
    budget = _absolute(copy.deepcopy(budget), Path(budget_base))
    sources = budget.get("sources", [])
    texts = [p.text for p in params]
    if len(set(texts)) != len(texts):
        raise InputError(SOURCE, "the same key is given twice")
    for p in params:
        resolve(p, sources)
        if p.selector == "simulation" and p.key == ("trials",) and trials is not None:
            raise InputError(SOURCE, f"'{p.text}' is swept: do not give {{param:trials}} too")
        if p.selector == "simulation" and p.key == ("seed",) and seed is not None:
            raise InputError(SOURCE, f"'{p.text}' is swept: do not give {{param:seed}} too")

    derived = copy.deepcopy(data)
    derived.pop("output", None)
    def absolute(v: str) -> str:
        p = Path(v).expanduser()
        return str((p if p.is_absolute() else base / p).resolve())

    derived["image"] = absolute(data["image"])
    if data.get("labels") is not None:
        derived["labels"] = absolute(data["labels"])
    for s in derived["structures"]:
        if s.get("file") is not None:
            s["file"] = absolute(s["file"])
    if isinstance(derived.get("target"), dict) and derived["target"].get("file") is not None:
        derived["target"]["file"] = absolute(derived["target"]["file"])
    derived["errors"] = budget
    derived.setdefault("simulation", {})
    if derived["simulation"] is None:
        derived["simulation"] = {}

    types = errormodels.source_types()
    variants, names = [], set()
    for combo in itertools.product(*[p.values for p in params]):
        d = copy.deepcopy(derived)
        values = {}
        for p, v in zip(params, combo, strict=True):
            values[p.text] = v
            if p.selector == "simulation":
                _put(d["simulation"], p.key, v)
            else:
                _put(d["errors"]["sources"][p.source_index], p.key, v)
        for p in params:   # validate what changed now, with the parameter named
            where = f"{SOURCE} {p.text}={value_text(values[p.text])}"
            if p.selector == "simulation":
                validate(Settings, d["simulation"], where, "simulation")
            else:
                item = d["errors"]["sources"][p.source_index]
                cls = types.get(item.get("type"))
                if cls is not None:
                    validate(cls.Config, item, where, f"errors.sources[{p.source_index}]")
        name = variant_name(case.name, values)
        if len(name) > 120 or name in names:
            name = safe_name(f"{case.name}--v{len(variants):03d}")
        names.add(name)
        d["name"] = name
        variants.append(Variant(name, values, d))
    return variants


def write_variants(variants: list[Variant], folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for v in variants:
        v.path = folder / f"{v.name}.yaml"
        text = "# derived by `margin sweep`: " + ", ".join(f"{k}={value_text(x)}" for k, x in v.values.items()) \
            + "\n" + yaml.safe_dump(v.data, sort_keys=False)
        if not (v.path.exists() and v.path.read_text() == text):
            tmp = v.path.with_name(f".{v.path.name}.tmp")
            tmp.write_text(text)
            tmp.replace(v.path)


SWEEP_FIXED = ["variant", "status", "structure", "margin_volume_mm3", "target_removed_mm3",
               "validation_estimate", "lower_bound", "certified", "margin_voxels", "preservation_target",
               "runtime_s", "wall_s", "message", "case_file", "output"]


def run_sweep(case_path: Path, sets: list[str], output_root: Path, jobs: int = 2, scheduler: str | None = None,
              redo: bool = False, trials: int | None = None, seed: int | None = None, on_result=None,
              on_variants=None) -> dict:
    """Derive, write and plan every variant; write sweep.csv, sweep.json and sweep.png."""
    if not sets:
        raise InputError(SOURCE, "give at least one {param:sets} <source>.<key>=v1,v2,...")
    parse_scheduler(scheduler)
    check_overrides(trials, seed)
    params = [parse_set(s) for s in sets]
    variants = derive(case_path, params, trials, seed)
    root = check_root(output_root)
    write_variants(variants, root / "variants")
    if on_variants is not None:
        on_variants(variants)
    tasks = [Task(v.name, str(v.path), str(root / v.name), trials, seed, redo) for v in variants]
    t0 = time.perf_counter()
    results = run_tasks(tasks, jobs, scheduler, on_result)
    wall = time.perf_counter() - t0
    texts = [p.text for p in params]
    rows_variants = []
    for v, r in zip(variants, results, strict=True):
        rows_variants.append({"name": v.name, "values": v.values, **{k: x for k, x in r.items() if k != "name"}})
    code = exit_code(results)
    doc = {"version": __version__, "case": str(Path(case_path).resolve()), "output_root": str(root),
           "executor": describe_executor(jobs, scheduler), "parameters": texts, "wall_s": round(wall, 3),
           "exit_code": code, "counts": {s: sum(r["status"] == s for r in results) for s in STATUSES},
           "variants": rows_variants}
    by_name = {v.name: v for v in variants}
    rows = table_rows(results, extra=lambda r: {"variant": r["name"],
                                                **{k: value_text(x) for k, x in by_name[r["name"]].values.items()}})
    root.mkdir(parents=True, exist_ok=True)
    write_table(rows, SWEEP_FIXED[:1] + texts + SWEEP_FIXED[1:], root / "sweep.csv")
    write_json(doc, root / "sweep.json")
    plot_sweep(doc, root / "sweep.png")
    return doc


def _numeric(values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def plot_sweep(doc: dict, path: Path) -> None:
    """Margin volume against the first parameter, one line per structure (and the target volume
    removed, dashed), one panel per combination of the other parameters."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    params = doc["parameters"]
    first, others = params[0], params[1:]
    variants = doc["variants"]
    xs = []
    for v in variants:
        if not any(value_text(v["values"][first]) == value_text(x) for x in xs):
            xs.append(v["values"][first])
    numeric = _numeric(xs)
    xpos = {value_text(x): (float(x) if numeric else i) for i, x in enumerate(xs)}
    combos = []
    for v in variants:
        c = tuple(value_text(v["values"][k]) for k in others)
        if c not in combos:
            combos.append(c)
    n = len(combos)
    ncols = min(3, n)
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(5.0 * ncols, 3.8 * nrows), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    for idx, combo in enumerate(combos):
        ax = axes[idx // ncols][idx % ncols]
        rows = [v for v in variants if tuple(value_text(v["values"][k]) for k in others) == combo]
        rows.sort(key=lambda v: xpos[value_text(v["values"][first])])
        names = []
        for v in rows:
            for s in v.get("structures") or []:
                if s["name"] not in names:
                    names.append(s["name"])
        for name in names:
            pts = []
            for v in rows:
                s = next((s for s in v.get("structures") or [] if s["name"] == name), None)
                pts.append((xpos[value_text(v["values"][first])],
                            s["margin_volume_mm3"] if s and v["status"] != "error" else float("nan")))
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=name)
        removed = [(xpos[value_text(v["values"][first])],
                    v.get("target_removed_mm3") if v["status"] != "error" else None) for v in rows]
        if any(r is not None for _, r in removed):
            ax.plot([p[0] for p in removed], [float("nan") if p[1] is None else p[1] for p in removed],
                    linestyle="--", color="grey", marker=".", label="target removed")
        if not numeric:
            ax.set_xticks(range(len(xs)), [value_text(x) for x in xs])
        ax.set_xlabel(first)
        ax.set_ylabel("volume (mm³)")
        ax.set_title(", ".join(f"{k}={c}" for k, c in zip(others, combo, strict=True)) or Path(doc["case"]).name,
                     fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    for idx in range(n, nrows * ncols):
        axes[idx // ncols][idx % ncols].set_visible(False)
    tmp = Path(path).with_name(f".{Path(path).name}.tmp.png")
    fig.savefig(tmp, dpi=220)           # 2x: sharp on high-density screens
    tmp.replace(path)
