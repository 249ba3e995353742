"""Other trainers' layouts from our datasets (DESIGN §8): ``light`` (the official LIGHT code's
InterAct layout), ``humanml3d`` (263 features at 20 fps), ``npz`` (our joints-npz interchange
files) and ``smplh`` (AMASS-style SMPL-H parameters fitted to the joints). Rows are streamed a row
group at a time; the output folder appears whole, with its ``manifest.json``, or not at all
(:class:`pipeline.export.common.Output`)."""

from __future__ import annotations

import time
from pathlib import Path

from ..shards.dataset import Dataset
from .common import (
    DEFAULT_KINDS,
    KINDS,
    SPLIT_CHOICES,
    ExportError,
    Output,
    ProgressFn,
    Selection,
    Tally,
    base_manifest,
    iter_selected,
    read_objects,
    total_rows,
)

FORMATS = ("light", "humanml3d", "npz", "smplh")

__all__ = ["DEFAULT_KINDS", "FORMATS", "KINDS", "SPLIT_CHOICES", "ExportError", "Selection", "export_dataset"]


def _writer(fmt: str, output: Output, ds, objects: dict, smplh_dir):
    if fmt == "humanml3d":
        from .humanml3d import HumanML3DWriter

        return HumanML3DWriter(output, objects)
    if fmt == "npz":
        from .npz import NpzWriter

        return NpzWriter(output, objects, ds.lock.recipe_name)
    if fmt == "light":
        from .light import LightWriter

        return LightWriter(output, objects, ds)
    from .smplh import SmplhWriter

    return SmplhWriter(output, smplh_dir)


def export_dataset(location: str, fmt: str, out: str | Path, selection: Selection | None = None, *,
                   smplh_dir: str | Path | None = None, progress: ProgressFn | None = None) -> dict:
    """Export the committed dataset at ``location`` to ``out`` in format ``fmt`` (:data:`FORMATS`).
    Returns the manifest (also written as ``out/manifest.json``): the dataset's lock sha256, the
    format and its version, rows exported and passed over by reason, files, bytes, seconds.
    ExportError (one line) for a bad format, output or option; the output is then left untouched."""
    if fmt not in FORMATS:
        raise ExportError(f"--format: must be one of {', '.join(FORMATS)}, got {fmt!r}")
    selection = selection or Selection()
    if fmt == "smplh":
        from .smplh import check_model_dir

        check_model_dir(smplh_dir)
    t0 = time.perf_counter()
    ds = Dataset.open(location)  # a newer format than this code reads is refused by its lock
    output = Output(out)
    try:
        objects = read_objects(ds)
        writer = _writer(fmt, output, ds, objects, smplh_dir)
        tally, total = Tally(), total_rows(ds)
        for rec in iter_selected(ds, selection, tally):
            skipped = tally.passed_over
            writer.add(rec, tally)
            tally.exported += tally.passed_over == skipped
            if progress:
                progress(tally.exported + tally.passed_over, total)
        if progress:  # rows passed over after the last one exported
            progress(tally.exported + tally.passed_over, total)
        manifest = base_manifest(ds, location, writer.name, writer.version, selection)
        manifest.update(writer.finish())
        manifest["rows"] = tally.as_dict()
        manifest["seconds"] = round(time.perf_counter() - t0, 3)
        return output.commit(manifest)
    except BaseException:
        output.abandon()
        raise
