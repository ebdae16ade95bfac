"""`make mutation`: mutation testing of the safety path with cosmic-ray (docs/mutation.md).

For each module of tests/mutation/modules.toml: cosmic-ray makes every mutant of the file (the
operator set there), writes each one to disk in a scratch copy of the repository — never in
this work tree — and runs the module's tests against it through tests/mutation/forkserver.py.
A mutant is killed when the tests fail (or time out). Survivors are matched against
tests/mutation/equivalent.toml (mutants shown to change no behaviour, each with its reason);
any other survivor fails the run.

    python tests/mutation/run.py                    # every module, two at a time
    python tests/mutation/run.py limiter frames     # some of them
    python tests/mutation/run.py --jobs 1 --out out/mutation

Writes OUT/summary.md (killed fraction per module) and OUT/survivors.md (the diff of every
survivor, with its explanation if it is a known equivalent). Exit status 0 only when every
survivor is a known equivalent and every module's tests pass unmutated.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
PYTEST_ARGS = ["-x", "-q", "-p", "no:cacheprovider", "-p", "no:randomly", "--no-header", "-W", "ignore::DeprecationWarning"]


@dataclass(frozen=True)
class ModuleSpec:
    name: str
    path: str
    tests: tuple[str, ...]
    functions: tuple[str, ...] = ()
    timeout: float = 60.0
    skip_annotations: bool = True


@dataclass
class Survivor:
    module: str
    operator: str
    line: int
    removed: str
    added: str
    diff: str
    reason: str | None = None


@dataclass
class ModuleResult:
    spec: ModuleSpec
    total: int = 0
    killed: int = 0
    timeouts: int = 0
    incompetent: int = 0
    survivors: list[Survivor] = field(default_factory=list)
    error: str | None = None
    seconds: float = 0.0
    done: bool = False

    @property
    def unexplained(self) -> list[Survivor]:
        return [s for s in self.survivors if s.reason is None]


def load_specs() -> tuple[list[ModuleSpec], list[str]]:
    data = tomllib.loads((HERE / "modules.toml").read_text())
    defaults = data.get("defaults", {})
    specs = [
        ModuleSpec(m["name"], m["path"], tuple(m["tests"]), tuple(m.get("functions", ())),
                   float(m.get("timeout", defaults.get("timeout", 60))), bool(m.get("skip-annotations", True)))
        for m in data["module"]
    ]
    return specs, list(defaults.get("exclude-operators", []))


def load_equivalents() -> list[dict[str, str]]:
    path = HERE / "equivalent.toml"
    return tomllib.loads(path.read_text()).get("equivalent", []) if path.exists() else []


def line_ranges(source: str, qualnames: tuple[str, ...]) -> list[tuple[int, int]]:
    """Line ranges (1-based, inclusive, decorators included) of the named functions/classes."""
    found: dict[str, tuple[int, int]] = {}

    def visit(body: list[ast.stmt], prefix: str) -> None:
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = prefix + node.name
                start = min([node.lineno] + [d.lineno for d in node.decorator_list])
                found[name] = (start, node.end_lineno or node.lineno)
                if isinstance(node, ast.ClassDef):
                    visit(node.body, name + ".")
            elif isinstance(node, (ast.Assign, ast.AnnAssign)):  # a module or class constant
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                for target in targets:
                    if isinstance(target, ast.Name):
                        found[prefix + target.id] = (node.lineno, node.end_lineno or node.lineno)

    visit(ast.parse(source).body, "")
    missing = [q for q in qualnames if q not in found]
    if missing:
        raise SystemExit(f"mutation: {missing} not found (modules.toml 'functions' out of date?)")
    return [found[q] for q in qualnames]


def annotation_spans(source: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """(start, end) positions (line 1-based, column 0-based) of every annotation in the module.

    Under `from __future__ import annotations` an annotation is a string nobody evaluates (in
    these modules: no pydantic model, no FastAPI signature), so a mutant inside one — `int | None`
    made `int & None` — changes no behaviour; cosmic-ray does not know that, so they are left out.
    """
    spans = []
    for node in ast.walk(ast.parse(source)):
        annotations = []
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = node.args
            annotations = [a.annotation for a in (*args.posonlyargs, *args.args, *args.kwonlyargs, args.vararg, args.kwarg)
                           if a is not None and a.annotation is not None] + ([node.returns] if node.returns else [])
        elif isinstance(node, ast.AnnAssign):
            annotations = [node.annotation]
        spans += [((a.lineno, a.col_offset), (a.end_lineno or a.lineno, a.end_col_offset or 0)) for a in annotations]
    return spans


def kernel_decorator_spans(source: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """(start, end) positions of every `@kernel(...)` decorator (controller.kernels.kernel).

    The mutants run with NUMBA_DISABLE_JIT=1, where `kernel(signature)` returns the function
    itself: removing the decorator or editing its signature string changes nothing a test could
    see here. The compiled function is checked against this same Python by tests/controller/
    test_kernels.py and tests/hwio/test_batch.py instead, so these are left out, not counted.
    """
    spans = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for d in node.decorator_list:
                if isinstance(d, ast.Call) and isinstance(d.func, ast.Name) and d.func.id == "kernel":
                    # the "@" is one column before the expression, where RemoveDecorator starts
                    spans.append(((d.lineno, max(d.col_offset - 1, 0)), (d.end_lineno or d.lineno, d.end_col_offset or 0)))
    return spans


def _inside(pos: tuple[int, int], spans: list[tuple[tuple[int, int], tuple[int, int]]]) -> bool:
    return any(start <= tuple(pos) < end for start, end in spans)


def scratch_copy() -> Path:
    """A copy of the work tree's files (tracked and untracked, not ignored) in a temporary directory."""
    dest = Path(tempfile.mkdtemp(prefix="powersteer-mutation-"))
    try:
        listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True,
                                capture_output=True).stdout.decode().split("\0")
        files = [f for f in listed if f and (ROOT / f).is_file()]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: everything but caches and data
        skip = {".git", "__pycache__", "out", "data", "artifacts", ".pytest_cache", "build"}
        files = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*")
                 if p.is_file() and not skip & set(p.relative_to(ROOT).parts)]
    for rel in files:
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, target)
    return dest


class Worker:
    """One scratch copy with its fork server; runs one module's session at a time."""

    def __init__(self, index: int) -> None:
        self.dir = scratch_copy()
        self.socket = str(self.dir / ".forkserver.sock")
        # NUMBA_DISABLE_JIT: the kernels (the limiter's, the loop's safety logic) run as the Python
        # they are written in, so the line tracer sees which tests execute them and a mutant is not
        # a 15-25 s compile; the compiled twins are checked against that Python by test_kernels.py
        env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", OPENBLAS_NUM_THREADS="1", MPLBACKEND="Agg", NUMBA_DISABLE_JIT="1")
        self.env = env
        self.log = open(self.dir / ".forkserver.log", "w")
        self.server = subprocess.Popen([sys.executable, str(self.dir / "tests/mutation/forkserver.py"), "serve", self.socket],
                                       cwd=self.dir, env=env, stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 120
        while not os.path.exists(self.socket):
            if self.server.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"mutation: the fork server did not start: {(self.dir / '.forkserver.log').read_text()}")
            time.sleep(0.1)
        self.index = index
        self.exec: subprocess.Popen[bytes] | None = None

    def files(self, spec: ModuleSpec) -> tuple[str, str]:
        """The unmutated copy of the module and the map of the lines each test executes."""
        return str(self.dir / f".mutation-{spec.name}.orig"), str(self.dir / f".mutation-{spec.name}.lines.json")

    def test_command(self, spec: ModuleSpec, mode: str = "select") -> list[str]:
        """The command cosmic-ray runs per mutant ("select": only the tests that run the mutated
        statement), or the one traced run on the unmutated code ("trace")."""
        original, lines = self.files(spec)
        fs = [sys.executable, "tests/mutation/forkserver.py"]
        if mode == "trace":
            return [*fs, "trace", self.socket, spec.path, lines, "--", *PYTEST_ARGS, *spec.tests]
        return [*fs, "run", self.socket, "--select", spec.path, original, lines, "--", *PYTEST_ARGS, *spec.tests]

    def close(self) -> None:
        if self.exec is not None and self.exec.poll() is None:
            os.killpg(self.exec.pid, signal.SIGKILL)
            self.exec.wait()
        self.server.terminate()
        try:
            self.server.wait(10)
        except subprocess.TimeoutExpired:
            self.server.kill()
        self.log.close()
        shutil.rmtree(self.dir, ignore_errors=True)

    def run_module(self, spec: ModuleSpec, excluded: list[str], equivalents: list[dict[str, str]]) -> ModuleResult:
        from cosmic_ray.work_db import WorkDB, use_db
        from cosmic_ray.work_item import WorkerOutcome, WorkResult

        result = ModuleResult(spec)
        started = time.monotonic()
        shutil.copy2(self.dir / spec.path, self.files(spec)[0])
        base = subprocess.run(self.test_command(spec, "trace"), cwd=self.dir, env=self.env, capture_output=True, text=True,
                              timeout=spec.timeout * 10)
        if base.returncode != 0:
            result.error = "the tests fail on the unmutated code:\n" + base.stdout[-3000:] + base.stderr[-2000:]
            return result
        cfg_path = self.dir / f".mutation-{spec.name}.toml"
        db_path = self.dir / f".mutation-{spec.name}.sqlite"
        command = " ".join(self.test_command(spec))
        cfg_path.write_text(
            "[cosmic-ray]\n"
            f"module-path = {json.dumps(spec.path)}\n"
            f"timeout = {spec.timeout}\n"
            "excluded-modules = []\n"
            f"test-command = {json.dumps(command)}\n"
            "[cosmic-ray.distributor]\nname = \"local\"\n"
        )
        cr = [sys.executable, "-m", "cosmic_ray.cli"]
        subprocess.run([*cr, "init", str(cfg_path), str(db_path)], cwd=self.dir, env=self.env, check=True, capture_output=True)
        source = (self.dir / spec.path).read_text()
        ranges = line_ranges(source, spec.functions) if spec.functions else None
        spans = (annotation_spans(source) if spec.skip_annotations else []) + kernel_decorator_spans(source)
        left_out = re.compile("|".join(f"(?:{e})" for e in excluded)) if excluded else None

        def skipped(m: Any) -> bool:
            return bool((left_out is not None and left_out.match(m.operator_name))
                        or (ranges is not None and not any(a <= m.start_pos[0] <= b for a, b in ranges))
                        or _inside(m.start_pos, spans))

        with use_db(str(db_path), WorkDB.Mode.open) as db:
            skip = [item.job_id for item in db.pending_work_items if any(skipped(m) for m in item.mutations)]
            db.set_multiple_results(skip, WorkResult(output="operator left out, outside the safety functions, in an annotation or a @kernel decorator",
                                                     worker_outcome=WorkerOutcome.SKIPPED))
            result.total = len(db.pending_work_items)
        progress = threading.Thread(target=_report_progress, args=(spec.name, str(db_path), result), daemon=True)
        progress.start()
        self.exec = subprocess.Popen([*cr, "exec", str(cfg_path), str(db_path)], cwd=self.dir, env=self.env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
        _, err = self.exec.communicate()
        if self.exec.returncode != 0:
            result.error = f"cosmic-ray exec failed: {err.decode(errors='replace')[-2000:]}"
        self.exec = None
        read_results(result, str(db_path), equivalents)
        result.seconds = time.monotonic() - started
        result.done = True
        return result


def read_results(result: ModuleResult, db_path: str, equivalents: list[dict[str, str]]) -> ModuleResult:
    """Count a finished session's outcomes into `result` (survivors matched against the equivalents)."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome

    result.total = result.killed = result.timeouts = result.incompetent = 0
    result.survivors = []
    with use_db(db_path, WorkDB.Mode.open) as db:
        for item, res in db.completed_work_items:
            if res.worker_outcome in (WorkerOutcome.SKIPPED, WorkerOutcome.NO_TEST):
                continue
            result.total += 1
            outcome = res.test_outcome.value if res.test_outcome is not None else "incompetent"
            output = res.output or ""
            if "forkserver: no exit status" in output:
                result.error = "the fork server died during the run; results are not trustworthy"
            if outcome == "killed":
                result.killed += 1
                result.timeouts += output == "timeout"
            elif outcome == "incompetent":
                result.incompetent += 1
            else:
                mutation = item.mutations[0]
                result.survivors.append(_survivor(result.spec.path, mutation.operator_name, mutation.start_pos[0],
                                                  res.diff or "", equivalents))
    result.survivors.sort(key=lambda s: (s.line, s.operator))
    return result


def _report_progress(name: str, db_path: str, result: ModuleResult, every_s: float = 120.0) -> None:
    """A line now and then while a module runs (a full run takes tens of minutes)."""
    import sqlite3

    while not result.done:
        time.sleep(every_s)
        if result.done:
            return
        try:
            with sqlite3.connect(db_path) as db:
                rows = dict(db.execute("select test_outcome, count(*) from work_results where worker_outcome != 'SKIPPED' "
                                       "group by test_outcome").fetchall())
        except sqlite3.Error:
            continue
        print(f"  {name}: {sum(rows.values())}/{result.total} mutants run, {rows.get('SURVIVED', 0)} survived so far", flush=True)


def _survivor(path: str, operator: str, line: int, diff: str, equivalents: list[dict[str, str]]) -> Survivor:
    body = [d for d in diff.splitlines() if not d.startswith(("---", "+++"))]
    removed = " ".join(d[1:].strip() for d in body if d.startswith("-") and d[1:].strip())
    added = " ".join(d[1:].strip() for d in body if d.startswith("+") and d[1:].strip())
    survivor = Survivor(path, operator, line, removed, added, diff)
    for eq in equivalents:
        if (eq["module"] == path and eq["operator"] == operator and eq["line"].strip() == removed
                and eq["mutant"].strip() == added and eq.get("context", "") in diff):
            survivor.reason = eq["reason"]
    return survivor


def write_reports(results: list[ModuleResult], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows = ["| module | file | mutants | killed | equivalent | other survivors | killed of non-equivalent | time |",
            "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        equivalent = len(r.survivors) - len(r.unexplained)
        relevant = r.total - equivalent - r.incompetent
        fraction = f"{(r.killed) / relevant:.1%}" if relevant else "—"
        rows.append(f"| {r.spec.name} | {r.spec.path} | {r.total} | {r.killed} | {equivalent} | {len(r.unexplained)} | {fraction} | "
                    f"{f'{r.seconds:.0f} s' if r.seconds else '—'} |" if r.error is None else f"| {r.spec.name} | {r.spec.path} | ERROR | | | | | |")
    errors = [f"\n{r.spec.name}: {r.error}" for r in results if r.error]
    (out / "summary.md").write_text("\n".join(rows) + "\n" + "".join(errors) + "\n")
    lines = []
    for r in results:
        for s in r.survivors:
            lines += [f"## {r.spec.name} line {s.line}: {s.operator}", "",
                      f"equivalent: {s.reason}" if s.reason else "**not explained**", "", "```diff", s.diff.strip(), "```", ""]
    (out / "survivors.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("modules", nargs="*", help="names from tests/mutation/modules.toml (default: all)")
    parser.add_argument("--jobs", type=int, default=2, help="modules run at once (one scratch copy each)")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "mutation")
    parser.add_argument("--report-only", action="store_true", help="rebuild the reports from the sessions kept in --out")
    args = parser.parse_args(argv)
    specs, excluded = load_specs()
    unknown = set(args.modules) - {s.name for s in specs}
    if unknown:
        parser.error(f"unknown module(s) {sorted(unknown)}; known: {[s.name for s in specs]}")
    chosen = [s for s in specs if not args.modules or s.name in args.modules]
    equivalents = load_equivalents()
    if args.report_only:  # the reports again from the sessions kept in OUT (after editing equivalent.toml)
        results = [read_results(ModuleResult(s), str(args.out / f"{s.name}.sqlite"), equivalents)
                   for s in chosen if (args.out / f"{s.name}.sqlite").exists()]
        write_reports(results, args.out)
        print((args.out / "summary.md").read_text())
        return 1 if any(r.error or r.unexplained for r in results) else 0
    workers: list[Worker] = []
    free: list[Worker] = []
    lock = threading.Lock()

    def run(spec: ModuleSpec) -> ModuleResult:
        with lock:
            worker = free.pop() if free else None
        if worker is None:
            worker = Worker(len(workers))
            with lock:
                workers.append(worker)
        try:
            res = worker.run_module(spec, excluded, equivalents)
        except Exception:  # noqa: BLE001 - one module's failure is reported, the others go on
            res = ModuleResult(spec, error=traceback.format_exc())
        finally:
            with lock:
                free.append(worker)
        db = worker.dir / f".mutation-{spec.name}.sqlite"
        if db.exists():  # kept for `cosmic-ray dump` / cr-html after the scratch copy is gone
            args.out.mkdir(parents=True, exist_ok=True)
            shutil.copy2(db, args.out / f"{spec.name}.sqlite")
        print(f"{spec.name}: {res.killed}/{res.total} killed, {len(res.survivors)} survived "
              f"({len(res.unexplained)} not explained), {res.seconds:.0f} s" + (f" — ERROR {res.error[:200]}" if res.error else ""),
              flush=True)
        return res

    def terminated(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, terminated)  # `kill PID` cleans up like Ctrl-C (a background job ignores SIGINT)
    pool = ThreadPoolExecutor(max_workers=max(1, args.jobs))
    try:
        results = list(pool.map(run, chosen))
    finally:  # also on Ctrl-C: stop the sessions and the fork servers, then the threads end
        for worker in list(workers):
            worker.close()
        pool.shutdown(wait=True, cancel_futures=True)
    write_reports(results, args.out)
    print((args.out / "summary.md").read_text())
    bad = [r for r in results if r.error or r.unexplained]
    if bad:
        print(f"survivors not explained or errors in: {[r.spec.name for r in bad]} (see {args.out / 'survivors.md'})")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
