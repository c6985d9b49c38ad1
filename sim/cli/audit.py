"""`composim audit`: the hidden dependence in a user's residual logs, and the interface it needs."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from sim.cli.common import check_format, emit, log, open_run
from sim.errors import UsageError
from sim.experiments.parameters import SEED
from sim.io.formats import to_csv, to_json


def cmd_audit(args) -> int:
    from sim import audit
    from sim.io.rundir import sha256

    check_format(args)
    if args.example is not None:
        if args.file is not None:
            raise UsageError("--example: writes a log to PATH; give it without FILE")
        path = audit.write_example_log(
            Path(args.example), seed=SEED.read(args.seed), force=args.force
        )
        log(f"audit: wrote the example log {path}; audit it with:")
        log(f"  composim audit {path} --sigmas sigma_p,sigma_v --group-by regime")
        return 0
    if args.file is None:
        raise UsageError("audit needs FILE, a residual log (or --example PATH to write one)")
    config = audit.audit_config(
        file=args.file,
        errors=args.errors,
        estimate=args.estimate,
        truth=args.truth,
        sigmas=args.sigmas,
        horizon=args.horizon,
        weights=args.weights,
        group_by=args.group_by,
        levels=args.levels,
        tolerance=args.tolerance,
        bootstrap=args.bootstrap,
        seed=args.seed,
        drop_missing=args.drop_missing,
    )
    if args.out and audit.file_inside(Path(args.out), Path(args.file)):
        raise UsageError(f"--out: '{args.out}' holds FILE; replacing it would delete the log")
    t0 = time.perf_counter()
    data = audit.load_log(config)
    run = open_run(args, "audit", config.as_dict())
    result = audit.run_audit(config, data, curves=run is not None)
    elapsed = time.perf_counter() - t0
    log(f"audit: {data.n} rows audited in {elapsed:.2f} s ({config.bootstrap} bootstrap resamples)")
    document = audit.audit_document(config, data, result)
    if args.format == "table":
        sys.stdout.write(audit.audit_table(document))
    else:
        emit(args, document, [])
    if run is not None:
        from viz.figures.audit import write_audit_figures

        figures = write_audit_figures(run, result, document)
        run.write_text("audit.json", to_json(document))
        run.write_text("audit.csv", to_csv(document["rows"], lists="columns"))
        run.write_text("audit.md", audit.audit_markdown(document, figures))
        # a pipe was read once: its hash is of the bytes read, not of a second reading
        digest = data.sha256 or sha256(Path(data.path))
        run.manifest["input"] = {"file": data.path, "sha256": digest}
        run.timing("audit", elapsed)
        run.finish()
    return 0
