"""The ``augment`` Prefect flow: a recipe in, a committed augmented dataset with its report out.

Stages: sources, correspondence models, retargeting, write shards, report (checks on the written
shards), commit. A fail-level check stops the build before the commit: the previous dataset stays
the committed one, the report goes to ``reports/failed-build/`` and the staged items are kept, so
a rerun (with the problem fixed or a threshold changed) reuses them.

Wiring only; the stages are :mod:`pipeline.augment`. Tasks pass small references (the dataset's
location, keys, the sources stage's file list, counts), except the sources stage's jobs, whose
objects and rows travel to and from the workers; everything that must persist is written into the
dataset's own store (a folder or a bucket), never into Prefect's result store (tasks have no cache
policy and do not persist results), so workers need no disk in common with the flow. The build
holds the output's lease (:mod:`pipeline.shards.lease`) from its first step to its commit.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

from prefect import flow, task
from prefect.cache_policies import NONE
from prefect.futures import as_completed
from prefect.states import Failed

from pipeline import augment as A
from pipeline import report as R
from pipeline.shards.dataset import Dataset
from pipeline.shards.files import check_location, is_uri, join, resolve
from pipeline.shards.lease import DEFAULT_TTL, BuildLease, check_lease
from schemas.recipe import Recipe

TASK = dict(cache_policy=NONE, persist_result=False, cache_result_in_memory=False, retries=0)
ITEMS_PER_TASK = 4
PARTS_PER_WORKER = 2  # sources tasks per worker and kind of job (objects, synthetic sequences, rows)


@task(name="sources", **TASK)
def sources_task(out: str, fn: Callable, jobs: list[tuple]) -> str:
    return A.run_staged(out, fn, jobs)


def spread(parts: int, out: str) -> Callable[[Callable, list[tuple]], list]:
    """The sources stage's mapper: the jobs in ``parts`` contiguous parts, one task each on the
    flow's task runner; the results in the jobs' order, handed back through the dataset's staging
    (Prefect keeps what a task returns for as long as the flow runs). (On 2 cores, the demo's
    sources stage: 52.6 s in 4 parts, 57.8 s in 8, 52-60 s in the flow's own process; the
    workers' start-up, ~15 s, is paid there instead of in the models stage.)"""
    def mapper(fn: Callable, jobs: list[tuple]) -> list:
        futures = [sources_task.submit(out, fn, part) for part in A.partition(jobs, parts)]
        return [r for f in futures for r in A.take_staged(out, f.result())]

    return mapper


@task(name="correspondence-model", **TASK)
def model_task(out: str, stage: A.SourceStage, plan: A.ModelPlan, settings: A.Settings) -> str:
    return A.ensure_model(out, stage, plan, settings.correspondence)


@task(name="retarget", **TASK)
def retarget_task(out: str, stage: A.SourceStage, items: list[A.Item], settings: A.Settings) -> list[dict]:
    return A.run_items(out, stage, items, settings)


@task(name="write-shards", **TASK)
def write_task(recipe: Recipe, out: str, stage: A.SourceStage, plan: A.BuildPlan,
               models: dict[str, A.ModelPlan]) -> A.PendingBuild:
    return A.write_build(recipe, out, stage, plan, models, _previous(out))


@task(name="report", **TASK)
def report_task(recipe: Recipe, out: str, pending: A.PendingBuild) -> dict:
    """Report on the written, uncommitted build into the staging area."""
    report = R.stage_report(out, pending.lock, pending.counts, recipe.checks, R.recipe_gate(recipe))
    _artifacts(report)
    return {"status": report.status, "failed": report.failed, "seconds": report.seconds}


def _artifacts(report: R.Report) -> None:
    """The report's summary as Prefect artifacts on the flow run: markdown and a checks table."""
    try:
        from prefect.artifacts import create_markdown_artifact, create_table_artifact

        s = report.summary
        create_markdown_artifact(markdown=R.markdown_summary(s), key="data-quality-report",
                                 description=f"data-quality report of {s['recipe']}: {s['status']}")
        create_table_artifact(table=[{k: c[k] for k in ("name", "observed", "warn", "fail", "status", "detail")}
                                     for c in s["checks"]], key="data-quality-checks",
                              description=f"checks of {s['recipe']}")
    except Exception:  # noqa: BLE001 -- artifacts need an API; the report on disk is what counts
        pass


@task(name="commit", **TASK)
def commit_task(out: str, pending: A.PendingBuild, lease: BuildLease) -> str:
    """Commit the build (its lease renewed first) and publish its report in ``reports/``."""
    lease.renew()  # publishing moves the reports before the commit: only while the lease is ours
    return R.publish_staged(out, lambda: A.commit_pending(out, pending, lease))


def _release_memory() -> None:
    """Hand the memory the last stage freed back to the system (Arrow's pool and the C heap keep
    freed memory for reuse; the flow process runs for as long as the build, and what one stage
    freed should not count against the next)."""
    import ctypes
    import gc

    import pyarrow as pa

    gc.collect()
    pa.default_memory_pool().release_unused()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def _previous(out: str) -> Dataset | None:
    return A.previous_build(out)[0]


@flow(name="augment", log_prints=False)
def augment_flow(recipe: Recipe, say: Callable[[str], None] | None = None,
                 progress: Callable[[str, int, int, str], None] | None = None, source_parts: int = 4,
                 lease: bool = True, lease_ttl: float = DEFAULT_TTL) -> dict:
    """Full or incremental build of ``recipe`` at ``recipe.output``. ``say`` gets a line per
    stage; ``progress(stage, done, total, note)`` the counts of the long stages ("models",
    "retarget"), reported through ``say`` when it is None; ``source_parts``: tasks per kind of
    sources job; ``lease``: hold the output's build lease (``lease_ttl`` seconds after its last
    heartbeat)."""
    say = say or (lambda m: None)
    if progress is None:
        def progress(stage, done, total, note):
            say(f"  {stage} {done}/{total}" + (f" ({note})" if note else ""))
    t0 = time.perf_counter()
    out = str(recipe.output)
    settings = A.check_recipe(recipe)
    if not is_uri(out):
        Path(out).mkdir(parents=True, exist_ok=True)
    with BuildLease(out, lease_ttl, enabled=lease) as claim:
        previous, note = A.previous_build(out)
        if note:
            say(note)
        t_src = time.perf_counter()
        stage = A.build_sources(recipe, out, previous, mapper=spread(source_parts, out),
                                progress=lambda m: say(f"{m} ({time.perf_counter() - t_src:.1f} s)"))
        _release_memory()
        index, objects = A.stage_index(out, stage), A.stage_objects(out, stage)
        models = A.plan_models(index, objects, settings.correspondence)
        items = A.plan_items(recipe, settings, index, objects, models)
        plan = A.classify(out, items, previous)
        # every model an item uses is an input of the build: one deleted since the last build is
        # trained again (training is deterministic: the same bytes)
        need = sorted({i.source_model for i in plan.items} | {i.target_model for i in plan.items})
        trained = [m for m in models.values() if m.model_id in need and m.model_id != A.PCA_MODEL
                   and not A.model_exists(out, m.model_id)]
        on_disk = set(need) - {m.model_id for m in trained} - {A.PCA_MODEL}
        idle = A.sources_without_contact(index)
        say(f"plan: {len(items)} items -- reuse {len(plan.reuse)}, resume {len(plan.resume)}, "
            f"compute {len(plan.compute)}, remove {len(plan.remove)}; "
            f"correspondence models: train {len(trained)}, reuse {len(on_disk)}"
            + (f"; {idle} source sequences without contact are not augmented" if idle else ""))
        if A.unchanged(recipe, previous, stage, plan, trained):
            summary = R.committed_summary(out) or {}
            say("nothing to rebuild: the committed dataset is this recipe's, every file as its lock lists")
            return {"counts": previous.info.counts, "reused": len(plan.reuse), "resumed": 0, "computed": 0,
                    "removed": 0, "models_trained": 0, "seconds": time.perf_counter() - t0, "retarget_seconds": 0.0,
                    "report": shown(out, join(resolve(out)[1], R.REPORTS)), "status": summary.get("status", "pass"), "output": out,
                    "unchanged": True}
        futures = [model_task.submit(out, stage, m, settings) for m in trained]
        if futures:
            progress("models", 0, len(futures), "")
        for k, f in enumerate(futures):
            progress("models", k + 1, len(futures), f"{f.result()} ready")
        moved = A.recompute_if_retrained_differs(out, plan, previous, [m.model_id for m in trained])
        if moved:
            say(f"retrained models differ from the previous build's: {len(moved)} reused items are computed")
        t_rt = time.perf_counter()
        chunks = A.retarget_tasks(plan.compute, ITEMS_PER_TASK)
        futures = [retarget_task.submit(out, stage, c, settings) for c in chunks]
        if futures:
            progress("retarget", 0, len(plan.compute), "")
        done = rejected = 0
        for f in as_completed(futures):
            rows = f.result()
            done += len(rows)
            rejected += sum(1 for r in rows if r.get("accepted") is False)
            progress("retarget", done, len(plan.compute), f"{rejected} rejected")
        retarget_s = time.perf_counter() - t_rt
        pending = write_task(recipe, out, stage, plan, models)
        _release_memory()
        checked = report_task(recipe, out, pending)
        _release_memory()
        if checked["status"] == "fail":
            A.abandon_pending(out, pending, claim)
            # the run fails with the checks as its data, not with a traceback in the log; run_augment
            # raises ChecksFailed for the caller
            return Failed(message="checks failed, build not committed",
                          data={"checks_failed": checked["failed"], "report": shown(out, R.reject_staged(out))})
        report = shown(out, commit_task(out, pending, claim))
        counts = pending.counts
        say(f"report: {checked['status']} ({checked['seconds']:.1f} s)")
    seconds = time.perf_counter() - t0
    return {"counts": counts, "reused": len(plan.reuse), "resumed": len(plan.resume),
            "computed": len(plan.compute), "removed": len(plan.remove), "models_trained": len(trained),
            "seconds": seconds, "retarget_seconds": retarget_s, "report": report, "status": checked["status"],
            "output": out, "unchanged": False}


def shown(location: str, path: str) -> str:
    """A path inside the dataset at ``location`` as a user names it (a store's URI, no query)."""
    if not is_uri(location):
        return path
    from pipeline.sources.remote import plain

    return plain(location).rstrip("/") + path[len(resolve(location)[1]):]


def task_runner(kind: str, workers: int | None = None, address: str | None = None):
    """The Prefect task runner for ``--runner``: threads, processes (default: all cores) or dask
    (a scheduler ``address``, or a local cluster of ``workers`` single-threaded processes)."""
    workers = workers or os.cpu_count() or 1
    if kind == "threads":
        from prefect.task_runners import ThreadPoolTaskRunner

        return ThreadPoolTaskRunner(max_workers=workers)
    if kind == "processes":
        from prefect.task_runners import ProcessPoolTaskRunner

        return ProcessPoolTaskRunner(max_workers=workers)
    if kind == "dask":
        from prefect_dask import DaskTaskRunner

        if address:
            return DaskTaskRunner(address=address)
        return DaskTaskRunner(cluster_class="distributed.LocalCluster",
                              cluster_kwargs={"n_workers": workers, "threads_per_worker": 1, "processes": True,
                                              "dashboard_address": None, "silence_logs": logging.ERROR})
    raise ValueError(f"runner: expected threads, processes or dask, got {kind!r}")


@functools.lru_cache(maxsize=None)
def _flow(runner: str, workers: int | None, address: str | None):
    """The flow with the task runner of ``runner`` (one per configuration: Prefect builds the
    parameter schema of every ``with_options`` copy, 65 ms here; each run enters a duplicate of the
    runner, never the runner itself)."""
    return augment_flow.with_options(task_runner=task_runner(runner, workers, address))


_SERVER = None  # this process's temporary Prefect server, started once, stopped at exit


@contextlib.contextmanager
def prefect_api():
    """One Prefect API for the whole run, shared with worker processes.

    With ``PREFECT_API_URL`` set (a ``prefect server start``, or a test harness) that server is
    used; otherwise one temporary local server is started for this process (once; it stops when
    the process exits). Its address is exported so process-pool and Dask workers report to it
    instead of each starting a temporary server of their own (which outlived a failed run)."""
    global _SERVER
    from prefect.settings import PREFECT_API_URL, temporary_settings

    url = configured = PREFECT_API_URL.value()
    if not url:
        if _SERVER is None:
            from prefect.server.api.server import SubprocessASGIServer

            _SERVER = SubprocessASGIServer()
            _SERVER.start()  # registers its own stop at exit
        url = _SERVER.api_url
    old = os.environ.get("PREFECT_API_URL")
    os.environ["PREFECT_API_URL"] = url
    try:
        if url == configured:  # the settings name it already (a copy of them costs 70 ms here)
            yield url
        else:
            with temporary_settings(updates={PREFECT_API_URL: url}):
                yield url
    finally:
        if old is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = old


def run_augment(recipe: Recipe, runner: str = "processes", workers: int | None = None,
                address: str | None = None, say: Callable[[str], None] | None = None,
                progress: Callable[[str, int, int, str], None] | None = None, lease: bool = True,
                lease_ttl: float = DEFAULT_TTL) -> dict:
    """Run the flow with the chosen task runner (checks the recipe and the output's store before
    starting Prefect)."""
    check_location(str(recipe.output))  # an unreachable store, a missing bucket, refused credentials
    A.check_recipe(recipe)
    A.previous_build(str(recipe.output))  # a dataset of a newer format is refused before Prefect starts
    if lease:
        check_lease(str(recipe.output))  # a store without an exclusive create is refused before Prefect starts
        # an output another build holds is refused in one line before Prefect starts (inside the
        # flow, Prefect would log the refusal's traceback first); the flow then claims it for good
        with BuildLease(str(recipe.output), lease_ttl):
            pass
    with prefect_api():
        if runner == "dask" and address:  # a cluster's size is not known here
            parts = PARTS_PER_WORKER * (workers or 8)
        else:
            parts = PARTS_PER_WORKER * (workers or os.cpu_count() or 1)
        state = _flow(runner, workers, address)(recipe, say, progress, parts, lease, lease_ttl, return_state=True)
    if state.is_failed():
        data = state.result(raise_on_failure=False)
        if isinstance(data, dict) and "checks_failed" in data:
            raise R.ChecksFailed(data["checks_failed"], data["report"])
    return state.result()  # the flow's result, or its exception raised
