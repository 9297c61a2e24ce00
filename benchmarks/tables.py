"""Benchmark tables generated from ``benchmarks/results/*.json``, written into the READMEs.

Every number comes from a results file (CPU runs ``<name>.json``, GPU runs ``<name>_gpu.json``), with the
machine record of the file it came from; a missing file (or a file without the fields a row needs) leaves
its rows out. The block sits between ``<!-- benchmarks:begin -->`` and ``<!-- benchmarks:end -->`` and is
replaced atomically (temp file + ``os.replace``). It has two renderings: ``benchmarks/README.md`` gets the
full tables, the top-level ``README.md`` the summary (``render(summary=True)``: the speed rows against PGMax
and GTSAM, and Table I / Table II against the paper), so that the README stays a five-minute read.

    python -m benchmarks.tables                      # rewrite the block in both READMEs
    python -m benchmarks.tables --check              # exit 1 if a README's block differs from the results
    python -m benchmarks.tables --print [--summary]  # print the full (or summary) block

Standard library only (no JAX): ``tests/test_readme_table.py`` regenerates the block and compares.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"
TARGETS = (ROOT / "README.md", ROOT / "benchmarks" / "README.md")
SUMMARY = {TARGETS[0]: True, TARGETS[1]: False}
"""Which rendering each README gets (``True``: the summary)."""
BEGIN = "<!-- benchmarks:begin -->"
END = "<!-- benchmarks:end -->"
DASH = "–"

# --------------------------------------------------------------------------------------------------
# Number formatting


def fmt_time(seconds: float) -> str:
    """``0.433 ms``, ``19.1 ms``, ``115 ms``, ``35.3 s``: three significant figures."""
    if seconds >= 1.0:
        return f"{seconds:.3g} s" if seconds < 1000 else f"{seconds:,.0f} s"
    ms = seconds * 1e3
    if ms >= 1.0:
        return f"{ms:.3g} ms"
    if ms >= 0.01:
        return f"{ms:.2g} ms" if ms < 0.1 else f"{ms:.2f} ms"
    return f"{ms * 1e3:.3g} us"


def fmt_ms(ms: float) -> str:
    """A duration given in milliseconds."""
    return fmt_time(ms * 1e-3)


def fmt_rate(per_s: float) -> str:
    """``5.63k``, ``359k``, ``185M``: three significant figures."""
    if per_s >= 1e6:
        return f"{per_s / 1e6:.3g}M"
    if per_s >= 1e3:
        return f"{per_s / 1e3:.3g}k"
    return f"{per_s:.3g}"


def fmt_ratio(r: float) -> str:
    """``308x``, ``7.0x``, ``0.052x``."""
    if r >= 10:
        return f"{r:.0f}x"
    if r >= 1:
        return f"{r:.1f}x"
    return f"{r:.2g}x"


def fmt_pct(share: float) -> str:
    """``30 %``, ``25.9 %``, ``2.5 %``: one decimal, none when it is 0."""
    p = f"{100.0 * share:.1f}"
    return f"{p.removesuffix('.0')} %"


def fmt_err(x: float) -> str:
    """A normalized error: two decimals."""
    return f"{x:.2f}"


def fmt_int(n: float) -> str:
    """``4,490``."""
    return f"{int(round(n)):,}"


def fmt_mb(mib: float) -> str:
    """``3.1 GiB``, ``980 MiB`` from MiB."""
    return f"{mib / 1024:.2g} GiB" if mib >= 1000 else f"{mib:.0f} MiB"


def slashed(values: Iterable[str | None]) -> str:
    """``a / b / c`` with a dash for a missing value."""
    return " / ".join(DASH if v is None else v for v in values)


# --------------------------------------------------------------------------------------------------
# Results and machines


class Results:
    """The results files of one folder, loaded once; ``get("discrete", gpu=True)`` or ``None``."""

    def __init__(self, folder: Path = RESULTS_DIR):
        self.folder = Path(folder)
        self._cache: dict[str, dict | None] = {}
        self.machines: list[tuple] = []  # distinct machine records, in order of first use
        self.used: set[tuple] = set()  # those tagged by the tables rendered since the last reset

    def get(self, name: str, gpu: bool = False) -> dict | None:
        """The parsed ``<name>.json`` (``<name>_gpu.json`` with ``gpu``), or ``None`` if absent."""
        file = f"{name}_gpu.json" if gpu else f"{name}.json"
        if file not in self._cache:
            path = self.folder / file
            self._cache[file] = json.loads(path.read_text()) if path.is_file() else None
        return self._cache[file]

    def first(self, name: str) -> tuple[dict, str] | None:
        """The CPU file if present, else the GPU one, with its file name; ``None`` if neither."""
        for gpu in (False, True):
            data = self.get(name, gpu)
            if data is not None:
                return data, f"{name}_gpu.json" if gpu else f"{name}.json"
        return None

    def both(self, name: str) -> list[tuple[dict, str]]:
        """The CPU file, then the GPU one, each with its file name, where present."""
        found = [(self.get(name, gpu), f"{name}_gpu.json" if gpu else f"{name}.json") for gpu in (False, True)]
        return [(data, file) for data, file in found if data is not None]

    def machine_tag(self, data: dict) -> str:
        """A letter (``A``, ``B``, ...) for the machine record of a results file."""
        key = machine_key(data.get("machine", {}))
        if key not in self.machines:
            self.machines.append(key)
        self.used.add(key)
        return chr(ord("A") + self.machines.index(key))


MACHINE_FIELDS = ("cpu", "cores", "python", "jax", "backend", "device", "gpu", "driver")


def machine_key(machine: dict) -> tuple:
    """The identifying fields of a machine record (load-dependent extras ignored)."""
    return tuple(machine.get(k) for k in MACHINE_FIELDS)


def describe_machine(key: tuple) -> str:
    """One line for a machine record: device, host CPU and cores, Python, JAX."""
    m = dict(zip(MACHINE_FIELDS, key, strict=True))
    if m["backend"] == "gpu":
        gpu = m["gpu"] or m["device"]
        device = f"{gpu} GPU" + (f" (driver {m['driver']})" if m["driver"] else "")
        host = f"host {m['cpu']}, {m['cores']} cores"
        parts = [device, host]
    else:
        parts = [f"{m['cpu']} CPU, {m['cores']} cores"]
    parts += [f"Python {m['python']}", f"JAX {m['jax']}"]
    return ", ".join(str(p) for p in parts)


def source(name: str, gpu: bool, data: dict) -> str:
    """``discrete.json`` (``(quick)`` added for a quick run)."""
    file = f"{name}_gpu.json" if gpu else f"{name}.json"
    return f"`{file}`" + (" (quick)" if data.get("quick") else "")


# --------------------------------------------------------------------------------------------------
# Speed table: CPU and GPU columns


def _grids(*datas: dict | None) -> list[tuple[str, int]]:
    """(grid, cells) over the discrete results given, by number of cells."""
    seen = {}
    for d in datas:
        for r in (d or {}).get("rows", []):
            seen[r["grid"]] = r["cells"]
    return sorted(seen.items(), key=lambda item: item[1])


def _row(d: dict, grid: str, case: str, steps: int | None = None) -> dict | None:
    for r in d["rows"]:
        if r["grid"] == grid and r["case"] == case and (steps is None or r["steps"] == steps):
            return r
    return None


def discrete_rows(res: Results) -> list[tuple[str, Callable[[dict], str | None], str]]:
    """(label, cell function of one results file, results name) for the discrete estimator."""
    cpu, gpu = res.get("discrete"), res.get("discrete", gpu=True)
    grids = _grids(cpu, gpu)
    if not grids:
        return []
    cells = " / ".join(fmt_int(c) for _, c in grids)
    names = " / ".join(g for g, _ in grids)

    def step(d):
        vals = [_row(d, g, "step") for g, _ in grids]
        return slashed(None if r is None else fmt_time(r["time_s"]) for r in vals)

    def batch(d):
        vals = [_row(d, g, "batch") for g, _ in grids]
        times = slashed(None if r is None else fmt_time(r["time_s"]) for r in vals)
        mem_key = "device_peak_mb" if d["machine"].get("backend") == "gpu" else "peak_rss_mb"
        mem = slashed(None if r is None or mem_key not in r else fmt_mb(r[mem_key]) for r in vals)
        what = "device" if mem_key == "device_peak_mb" else "RSS"
        return f"{times} (peak {what} {mem})"

    batch_row = next((r for d in (cpu, gpu) if d for r in d["rows"] if r["case"] == "batch"), None)
    rows = [(f"discrete online step (`filter_step`), {cells} states ({names})", step, "discrete")]
    t_max = max((s["steps"] for d in (cpu, gpu) if d for s in d["summary"]), default=None)
    for g, c in grids:

        def decode(d, g=g):
            s = next((s for s in d["summary"] if s["grid"] == g and s["steps"] == t_max), None)
            if s is None:
                return None
            pg = _row(d, g, "pgmax", t_max)
            same = (
                ""
                if pg is None or "same_path_as_native" not in pg
                else (", same MAP" if pg["same_path_as_native"] else ", MAP differs")
            )
            ratio = fmt_ratio(s["pgmax_over_native"])
            return f"{fmt_time(s['native_s'])} vs {fmt_time(s['pgmax_s'])} ({ratio}{same})"

        rows.append((f"discrete decode T = {t_max}, native vs PGMax, {g} ({fmt_int(c)} states)", decode, "discrete"))
    if batch_row is not None:
        label = f"batched decode, {fmt_int(batch_row['batch'])} logs x {batch_row['steps']} steps, {cells} states"
        rows.append((label, batch, "discrete"))
    return rows


def estimator_rows(res: Results) -> list[tuple[str, Callable[[dict], str | None], str]]:
    """Continuous estimator: online update, the same graph on GTSAM, vmapped windows, one LM solve."""
    rows = []
    est = res.get("estimator") or res.get("estimator", gpu=True)
    if est is not None:

        def step(d):
            s = d["online_step"]
            its = s["iterations_median"]
            jitted = s.get("jitted_median_ms")  # absent: a record of the jitted step alone, before online_step
            api = f"; jitted `step` {fmt_ms(jitted)}" if jitted else ", jitted `step`"
            cell = f"{fmt_ms(s['median_ms'])} median ({its:g} LM iteration{'' if its == 1 else 's'}{api})"
            processes = d.get("online_step_processes")
            if processes:  # fresh processes: XLA's intra-op pool of one worker, and as it comes
                spread = {}
                for name, runs in processes.items():
                    medians = [r["median_ms"] for r in runs]
                    spread[name] = f"{fmt_ms(min(medians))} - {fmt_ms(max(medians))}"
                cell = (
                    f"{cell}, intra-op pool of one (median of {len(processes['pool_of_one'])} processes: "
                    f"{spread['pool_of_one']}; XLA's default pool {spread['default_pool']})"
                )
            return cell

        def fixed_lag(d):
            g = d["gtsam"]
            if g is None:  # no GTSAM where this ran (the GPU machine)
                return None
            ours, theirs = g["ours_estimation_step"]["median_ms"], g["gtsam_fixed_lag"]["median_ms"]
            return f"{fmt_ms(ours)} vs {fmt_ms(theirs)} ({fmt_ratio(g.get('ratio_fixed_lag', theirs / ours))})"

        def batch_lm(d):
            g = d["gtsam"]
            if g is None:
                return None
            ours, theirs = g["ours_batch_lm"]["median_ms"], g["gtsam_batch_lm"]["median_ms"]
            return f"{fmt_ms(ours)} vs {fmt_ms(theirs)} ({fmt_ratio(g.get('ratio_batch_lm', theirs / ours))})"

        def vmapped(d):
            rates = slashed(f"{b['windows_per_s']:.3g}" for b in d["batched_step"])
            return f"{rates} windows/s (batches of {' / '.join(fmt_int(b['batch']) for b in d['batched_step'])})"

        factors = est.get("gtsam", {}).get("factors_per_window")
        graph = f"estimation graph ({factors} factors)" if factors else "estimation graph"
        rows += [
            (
                "continuous update (`control.loop.online_update`: front-end + estimator, receding horizon)",
                step,
                "estimator",
            ),
            (f"continuous update, {graph}: ours vs GTSAM `BatchFixedLagSmoother`", fixed_lag, "estimator"),
            (f"full batch, {graph}: our LM `solve` vs GTSAM LM", batch_lm, "estimator"),
            ("vmapped `control.loop.update`, one update of a batch of windows", vmapped, "estimator"),
        ]
    micro = res.get("solver_micro") or res.get("solver_micro", gpu=True)
    if micro is not None:

        def solve(d):
            one = fmt_ms(d["solve_1_iteration"]["median_ms"])
            return f"{fmt_ms(d['solve']['median_ms'])} median (one iteration {one})"

        label = (
            f"LM solve, {micro['steps']}-step window ({micro['tangent_dim']} dims, {micro['factors']} factors, "
            f"{micro['iterations']} iterations)"
        )
        rows.append((label, solve, "solver_micro"))
    return rows


def friction_rows(res: Results) -> list[tuple[str, Callable[[dict], str | None], str]]:
    """Friction-model rollouts and fits."""
    fr = res.get("friction") or res.get("friction", gpu=True)
    if fr is None:
        return []
    ro = fr["rollout"]

    def single(d):
        return f"{fmt_rate(d['rollout']['single_steps_per_s'])} steps/s"

    def batch(d):
        return f"{fmt_rate(d['rollout']['batch_steps_per_s'])} steps/s"

    def fit(d):
        fits = d["fit"]
        lo, hi = min(f["fit_s"] for f in fits), max(f["fit_s"] for f in fits)
        first = max(f["fit_first_call_s"] for f in fits)
        span = fmt_time(lo) if fmt_time(lo) == fmt_time(hi) else f"{fmt_time(lo)} - {fmt_time(hi)}"
        return f"{span} (first call up to {fmt_time(first)})"

    rows = [
        (f"friction rollout, one trajectory of {ro['steps_per_trajectory']} steps", single, "friction"),
        (
            f"friction rollouts, {fmt_int(ro['trajectories'])} x {ro['steps_per_trajectory']} steps (vmap)",
            batch,
            "friction",
        ),
    ]
    if fr.get("fit"):
        f0 = fr["fit"][0]
        rows.append((f"friction fit, {f0['logs']} logs x {f0['steps_per_log']} steps, per object", fit, "friction"))
    ident = res.get("friction_identification") or res.get("friction_identification", gpu=True)
    if ident is not None:
        sp = ident["fit_speed"]

        def per_log(d):
            s = d["fit_speed"]
            return f"{fmt_time(s['run_s'])} (compilation {fmt_time(s['compile_s'])} apart)"

        label = f"friction fit per log, {fmt_int(sp['logs'])} logs x {sp['steps']} steps in one vmapped solve"
        rows.append((label, per_log, "friction_identification"))
    return rows


def mjx_rows(res: Results) -> list[tuple[str, Callable[[dict], str | None], str]]:
    """MJX batched rollouts against classic MuJoCo on the same host."""
    datas = [d for d in (res.get("mjx"), res.get("mjx", gpu=True)) if d is not None]
    if not datas:
        return []
    obj = datas[0].get("object", "")
    batches = sorted({m["batch"] for d in datas for m in d["mjx"]})
    rows = []
    for b in batches:

        def cell(d, b=b):
            m = next((m for m in d["mjx"] if m["batch"] == b), None)
            if m is None:
                return None
            return f"{fmt_rate(m['steps_per_s'])} steps/s ({fmt_ratio(m['ratio_to_classic'])} classic)"

        rows.append((f"MJX physics steps, {obj}, batch {fmt_int(b)}", cell, "mjx"))

    def classic(d):
        return f"{fmt_rate(d['classic']['steps_per_s'])} steps/s (host CPU)"

    rows.append((f"classic MuJoCo `mj_step`, {obj}", classic, "mjx"))
    for b in sorted({m["batch"] for d in datas for m in d.get("closed_loop", [])}):

        def loop(d, b=b):
            m = next((m for m in d.get("closed_loop", []) if m["batch"] == b), None)
            if m is None:
                return None
            return f"{m['episodes_per_s']:.3g} episodes/s ({m['control_steps']} steps each)"

        rows.append((f"MJX closed-loop episodes (estimator in the loop), {obj}, batch {fmt_int(b)}", loop, "mjx"))
    return rows


def cli_cache_rows(res: Results) -> list[tuple[str, Callable[[dict], str | None], str]]:
    """The second ``texterity estimate`` in a fresh process against the first (``benchmarks/cli_cache.py``)."""
    cc = res.get("cli_cache") or res.get("cli_cache", gpu=True)
    if cc is None:
        return []

    def cell(d):
        m = d["median_s"]
        return (
            f"{fmt_time(m['second'])} vs {fmt_time(m['first'])} ({d['second_over_first']:.2f} of the first; "
            f"`--no-cache` {fmt_time(m['no_cache'])}; median of {d['repeats']})"
        )

    label = (
        f"`texterity estimate`, {cc['logs']} logs x {cc['steps']} steps of {cc['object']}, fresh process: "
        "second run vs first (disk caches)"
    )
    return [(label, cell, "cli_cache")]


def is_headline_speed(label: str) -> bool:
    """A speed row of the summary: ours against the PGMax and GTSAM references."""
    return "PGMax" in label or "GTSAM" in label


def speed_table(res: Results, summary: bool = False) -> list[str]:
    """Markdown lines of the speed table (CPU column from ``<name>.json``, GPU from ``<name>_gpu.json``);
    ``summary``: only the rows against PGMax and GTSAM."""
    specs = [*discrete_rows(res), *estimator_rows(res), *friction_rows(res), *mjx_rows(res), *cli_cache_rows(res)]
    if summary:
        specs = [spec for spec in specs if is_headline_speed(spec[0])]
    lines = []
    for label, cell, name in specs:
        cells, files = [], []
        for gpu in (False, True):
            d = res.get(name, gpu)
            value = None
            if d is not None:
                try:
                    value = cell(d)
                except (KeyError, IndexError, TypeError, ValueError) as e:
                    print(f"tables: {name}{'_gpu' if gpu else ''}.json lacks {e!r} for {label!r}", file=sys.stderr)
            if value is None:
                cells.append(DASH)
            else:
                cells.append(f"{value} [{res.machine_tag(d)}]")
                files.append(source(name, gpu, d))
        if files:
            lines.append(f"| {label} | {cells[0]} | {cells[1]} | {', '.join(files)} |")
    if not lines:
        return []
    return ["| what | CPU | GPU | results |", "|---|---|---|---|", *lines]


# --------------------------------------------------------------------------------------------------
# Accuracy and closed-loop tables: one row per experiment


def accuracy_table(res: Results, summary: bool = False) -> list[str]:
    """Mean normalized error per stage (single shot, discrete, continuous) per experiment; ``summary``: the
    paper's Table I and the MJX episodes of the paper's objects only."""
    rows = []

    def add(label, errs, data, file, headline=False):
        if summary and not headline:
            return
        cells = [DASH if errs.get(s) is None else fmt_err(errs[s]) for s in ("single_shot", "discrete", "continuous")]
        tag = DASH if data is None else res.machine_tag(data)
        quick = " (quick)" if data is not None and data.get("quick") else ""
        rows.append(f"| {label} | {' | '.join(cells)} | {tag} | {file}{quick} |")

    def guarded(fn):
        try:
            fn()
        except (KeyError, IndexError, TypeError, ValueError, ZeroDivisionError) as e:
            print(f"tables: accuracy row skipped ({e!r})", file=sys.stderr)

    val = res.first("mjx_validation")
    paper = None
    if val is not None:
        paper = val[0].get("paper", {}).get("table_i", {}).get("overall")
        if paper:
            add("paper (TEXterity Table I, 4 objects)", paper, None, f"`{val[1]}` (paper record)", headline=True)

    def synthetic_frames():
        d, file = res.first("single_shot")
        o = next(o for o in d["overall"] if o["object"] == "overall")
        n = len(o["objects"]) * d["settings"]["eval_frames"]
        label = f"single frames, synthetic: {fmt_int(n)} poses, {len(o['objects'])} objects"
        add(label, {"single_shot": o["single_shot"]["normalized_error"]}, d, f"`{file}`")

    def synthetic_episodes():
        d, file = res.first("discrete_accuracy")
        episodes = sum(r["episodes"] for r in d["rows"])
        steps = d["rows"][0]["steps"]
        label = f"kinematic episodes, synthetic: {episodes} x {steps} steps, {len(d['rows'])} objects"
        add(label, d["overall"], d, f"`{file}`")

    def closed_loop():
        d, file = res.first("closed_loop")
        o = d["overall"]
        label = f"closed loop, friction-model plant: {o['episodes']} episodes x {d['steps']} steps"
        add(label, o["normalized_error"], d, f"`{file}`")

    def mjx(d, file, key, what):
        o = d["overall"][key]
        logs = sum(r["table_i"]["logs"] for r in d["objects"] if r["object"] in o["objects"] and "table_i" in r)
        steps = {r["table_i"]["sizes"]["steps"] for r in d["objects"] if "table_i" in r}
        steps_txt = f" x {steps.pop()} steps" if len(steps) == 1 else ""
        label = f"MJX open-loop episodes: {logs}{steps_txt}, {len(o['objects'])} objects ({what})"
        add(label, o["normalized_error"], d, f"`{file}`", headline=key == "paper_objects")

    if res.first("single_shot") and not summary:
        guarded(synthetic_frames)
    if res.first("discrete_accuracy") and not summary:
        guarded(synthetic_episodes)
    if res.first("closed_loop") and not summary:
        guarded(closed_loop)
    for d, file in res.both("mjx_validation"):
        if "normalized_error" in d["overall"]["all"]:
            guarded(lambda d=d, file=file: mjx(d, file, "all", "all"))
            guarded(lambda d=d, file=file: mjx(d, file, "paper_objects", "the paper's"))
    if not rows or (paper and len(rows) == 1):
        return []
    head = "| mean normalized error | single shot | discrete | continuous | machine | results |"
    return [head, "|---|---|---|---|---|---|", *rows]


def closed_loop_table(res: Results, summary: bool = False) -> list[str]:
    """Closed-loop goal success (and simulated insertion on MJX) per experiment; ``summary``: the paper's
    Table II and the MJX episodes of the paper's objects only."""
    rows = []

    def guarded(fn):
        try:
            fn()
        except (KeyError, IndexError, TypeError, ValueError, ZeroDivisionError) as e:
            print(f"tables: closed-loop row skipped ({e!r})", file=sys.stderr)

    val = res.first("mjx_validation")

    def paper():
        d, file = val
        t2 = d["paper"]["table_ii"]
        n = 10 * len(t2)  # the paper's Table II: successes out of 10 per object
        s1, s05 = sum(v[0] for v in t2.values()), sum(v[1] for v in t2.values())
        ins = f"{fmt_pct(s1 / n)} / {fmt_pct(s05 / n)}"
        rows.append(
            f"| paper (TEXterity Table II, {len(t2)} objects) | {n} | {DASH} | {ins} | {DASH} "
            f"| `{file}` (paper record) |"
        )

    def friction_plant():
        d, file = res.first("closed_loop")
        o = d["overall"]
        goals = len({e["goal_index"] for e in d["episodes"]})
        wins = sum(bool(e["success"]) for e in d["episodes"])
        label = (
            f"friction-model plant (parameters up to {fmt_pct(d['plant_spread'])} off the prior): "
            f"{goals} goals x {d['seeds']} seeds x {d['steps']} steps"
        )
        success = f"{fmt_pct(o['success_rate'])} ({wins}/{o['episodes']})"
        rows.append(f"| {label} | {o['episodes']} | {success} | {DASH} | {res.machine_tag(d)} | `{file}` |")

    def mjx(d, file, key, what):
        o = d["overall"][key]
        closed = [r["table_ii"] for r in d["objects"] if r["object"] in o["closed_loop_objects"] and "table_ii" in r]
        episodes = sum(c["episodes"] for c in closed)
        steps = {c["steps"] for c in closed}
        steps_txt = f", {steps.pop()} steps" if len(steps) == 1 else ""
        k = d.get("hypotheses", 1)
        hypotheses = f", {k} hypotheses" if k > 1 else ""
        label = f"MJX plant, domain randomised: {len(closed)} objects ({what}){steps_txt}{hypotheses}"
        ins = f"{fmt_pct(o['insertion_success']['1mm'])} / {fmt_pct(o['insertion_success']['0.5mm'])}"
        rows.append(
            f"| {label} | {episodes} | {fmt_pct(o['goal_success_rate'])} | {ins} | {res.machine_tag(d)} | `{file}` |"
        )

    if val is not None:
        guarded(paper)
    if res.first("closed_loop") and not summary:
        guarded(friction_plant)
    for d, file in res.both("mjx_validation"):
        if "goal_success_rate" in d["overall"]["all"]:
            if not summary:
                guarded(lambda d=d, file=file: mjx(d, file, "all", "all"))
            guarded(lambda d=d, file=file: mjx(d, file, "paper_objects", "the paper's"))
    if not rows or (val is not None and len(rows) == 1):
        return []
    head = "| closed-loop regrasp | episodes | goal success | insertion 1 mm / 0.5 mm clearance | machine | results |"
    return [head, "|---|---|---|---|---|---|", *rows]


# --------------------------------------------------------------------------------------------------
# The block and the READMEs


def render(folder: Path = RESULTS_DIR, summary: bool = False) -> str:
    """The generated block, markers included (no trailing newline); ``summary``: the headline rows only
    (the top-level README's rendering), else every table (``benchmarks/README.md``'s)."""
    res = Results(folder)
    if summary:  # letter the machines as the full tables do, so that a summary row is its full table's row
        speed_table(res), accuracy_table(res), closed_loop_table(res)
        res.used = set()
    speed = speed_table(res, summary)
    accuracy, closed = accuracy_table(res, summary), closed_loop_table(res, summary)
    out = [BEGIN, "<!-- generated by `python -m benchmarks.tables` from benchmarks/results/*.json; do not edit -->", ""]
    if speed:
        what = "against the reference implementations, " if summary else ""
        out += [
            f"Speed ({what}medians after warm-up; `[A]` etc. name the machine, listed below; `–`: not measured there):",
            "",
            *speed,
            "",
        ]
    if accuracy:
        table_i = "the paper's Table I; " if summary else ""
        out += [
            f"Accuracy ({table_i}normalized error: |rotation error| in rad + translation error / half the object "
            "length, as the paper's):",
            "",
            *accuracy,
            "",
        ]
    if closed:
        out += [
            "Closed loop (the paper's Table II: regrasp, then a simulated insertion):" if summary else "Closed loop:"
        ]
        out += ["", *closed, ""]
    if res.used:
        out += ["Machines:", ""]
        out += [f"- [{chr(ord('A') + i)}] {describe_machine(k)}" for i, k in enumerate(res.machines) if k in res.used]
        out += [""]
    if not (speed or accuracy or closed):
        out += ["No results in `benchmarks/results/` yet.", ""]
    elif summary:
        out += ["Every table, the scripts and how each number was measured: `benchmarks/README.md`.", ""]
    out.append(END)
    return "\n".join(out)


def splice(text: str, block: str, path: Path | str = "README") -> str:
    """``text`` with the part from ``BEGIN`` to ``END`` (inclusive) replaced by ``block``."""
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"{path}: no {BEGIN} ... {END} block")
    return text[:start] + block + text[end + len(END) :]


def current_block(text: str, path: Path | str = "README") -> str:
    """The block in ``text``, markers included."""
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"{path}: no {BEGIN} ... {END} block")
    return text[start : end + len(END)]


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temp file in the same folder and ``os.replace``."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        if path.exists():
            os.chmod(tmp, path.stat().st_mode & 0o777)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main(argv: list[str] | None = None) -> int:
    """Rewrite (or ``--check``, or ``--print``) the benchmark block of the READMEs."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if a README's block is out of date")
    parser.add_argument("--print", action="store_true", help="print the block, touch nothing")
    parser.add_argument("--summary", action="store_true", help="with --print: the top-level README's summary")
    parser.add_argument("--results", type=Path, default=RESULTS_DIR, help="results folder")
    args = parser.parse_args(argv)
    if args.print:
        print(render(args.results, args.summary))
        return 0
    blocks = {summary: render(args.results, summary) for summary in (False, True)}
    stale = []
    for path in TARGETS:
        text = path.read_text(encoding="utf-8")
        new = splice(text, blocks[SUMMARY[path]], path)
        if new == text:
            continue
        if args.check:
            stale.append(path)
        else:
            write_atomic(path, new)
            print(f"updated {path.relative_to(ROOT)}")
    if stale:
        names = ", ".join(str(p.relative_to(ROOT)) for p in stale)
        print(f"out of date: {names}; run `python -m benchmarks.tables`", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
