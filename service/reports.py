"""The JSON report of a synthesized motion, as `lowdim synth --report` writes it and the
service serves it at ``/v1/jobs/{id}/report.json``."""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any

from solver.body import build_body
from solver.bvh import format_bvh, parse_bvh
from solver.check import CheckReport, check_motion
from solver.database import MotionDatabase
from solver.synthesis import SynthesisResult


def _finite_or_none(row: dict[str, object]) -> dict[str, object]:
    """JSON has no NaN: a metric with no frames to measure is null."""
    return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in row.items()}


def validity_summary(check: CheckReport) -> dict[str, Any]:
    """Pass/fail with the broken limits and every metric."""
    return {
        "passed": check.passed,
        "failures": list(check.failures),
        "metrics": [_finite_or_none(asdict(row)) for row in check.rows()],
    }


def synthesis_report(
    result: SynthesisResult, db: MotionDatabase, check: CheckReport | None = None
) -> dict[str, Any]:
    """Stages, objective terms, the basis (its clips, chosen by the spec or by ``auto``,
    and d), body model, validity, time series and the solved unknowns (``(N,)`` in
    :func:`solver.problem.split_unknowns`' layout, to render or inspect the motion again)
    of one solve.

    The validity is that of the BVH as written (its numbers rounded to the file's
    digits), so that `lowdim check` of the file says the same: where a stance's normal
    force nearly vanishes, the centre of pressure amplifies even the last digit.
    """
    spec = result.solved_spec
    record = db.get(spec.character.clip)
    body = build_body(result.motion.skeleton, record.convention, spec.character.mass_kg)
    if check is None:
        written = parse_bvh(
            format_bvh(result.motion), length_unit=result.motion.skeleton.length_unit
        )
        check = check_motion(written, spec, body, db=db)
    return {
        "spec": spec.name,
        "converged": result.converged,
        "metres_per_unit": result.motion.skeleton.length_unit,
        "body_mass_kg": spec.character.mass_kg,
        "body": {
            "model": "de Leva 1996",
            "convention": record.convention,
            "segments": {
                result.motion.skeleton.names[j]: round(float(m), 4)
                for j, m in enumerate(body.mass)
                if m > 0
            },
        },
        "basis": {"clips": list(result.basis_clips), "dims": result.basis_dims},
        "durations_s": [round(d, 6) for d in result.durations],
        "solved_spec": spec.model_dump(mode="json", exclude_none=True),
        "stages": [asdict(s) for s in result.stages],
        "conflicts": [asdict(c) for c in result.conflicts],
        "objective_terms": result.terms,
        "validity": validity_summary(check),
        "series": result.series.to_json(),
        "unknowns": result.unknowns.tolist(),
    }
