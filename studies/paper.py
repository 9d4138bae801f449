"""The paper's experiment: tetra2dof on the 25-pose grid, simulated with the spec's true
geometry and noise, checked for identifiability, then calibrated (what ``redcal demo`` runs).

    python -m redcal.studies.paper [--out DIR] [--seed N] [--quiet]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from redcal.estimation import records
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.identifiability import Identifiability, analyse
from redcal.estimation.io import geometry_dict, measurement_frame, write_table
from redcal.estimation.mechanisms import get
from redcal.estimation.redundancy import redundancy
from redcal.estimation.results import CalibrationResult
from redcal.estimation.simulate import grid, simulate
from redcal.estimation.transforms import reading_covariance

DATA = Path(__file__).resolve().parents[1] / "data"


@dataclass
class PaperExperiment:
    q: np.ndarray
    g_true: np.ndarray
    Sigma_as: np.ndarray
    nominal: Identifiability  # identifiability of all default parameters at nominal g
    at_truth: Identifiability  # the same at the true geometry
    result: CalibrationResult

    @property
    def claim_holds(self) -> bool:
        return self.nominal.full_rank and not self.at_truth.weak_combinations()

    def verdict(self) -> str:
        m = self.result.model
        n = len(self.nominal.names)
        K = len(self.q)
        lines = [
            f"The paper's claim: all {n} geometry parameters can be calibrated from the {K} poses."
        ]
        if self.claim_holds:
            lines.append(f"Verdict: CONFIRMED. The identification matrix has full rank {n}.")
            return "\n".join(lines)
        lines.append(
            f"Verdict: REFUTED. At the nominal geometry the identification matrix of the {K} poses "
            f"has rank {self.nominal.rank} of {n}."
        )
        for c in self.nominal.null_combinations():
            lines.append(f"  not identifiable: {c}")
        s = self.at_truth.singular_values
        if self.at_truth.weak_combinations():
            lines.append(
                f"  at the true geometry the smallest singular value is {s[-1]:.3g} "
                f"(tolerance units, largest {s[0]:.3g}): that combination's predicted std is "
                f"{1 / s[-1]:.0f} tolerances, "
                f"so it stays practically unidentifiable."
            )
        fixed = [
            m.parameter_names[i]
            for i in range(len(m.nominal))
            if i not in self.result.free and not m.parameters[i].extra
        ]
        lines.append(
            f"Fixed at nominal: {', '.join(fixed)}; "
            f"the other {len(self.result.free)} parameters are "
            "calibrated (table above)."
        )
        return "\n".join(lines)


def run_experiment(seed: int | None = None) -> PaperExperiment:
    model = get("tetra2dof")
    sc = model.scenario
    g_true = model.true_geometry()
    Sigma = reading_covariance(model, sc["sigma_a"], sc["sigma_s"])
    q = simulate(
        model, grid(model, sc["grid"]), g_true, Sigma, sc["seed"] if seed is None else seed
    )
    nominal = analyse(model, redundancy(model, q, model.nominal, Sigma).H, Sigma)
    at_truth = analyse(model, redundancy(model, q, g_true, Sigma).H, Sigma)
    result = Calibrator(model, fix=nominal.dependent, Sigma_as=Sigma).fit(q)
    return PaperExperiment(q, g_true, Sigma, nominal, at_truth, result)


def write_data(exp: PaperExperiment, folder: Path = DATA) -> None:
    """The demo dataset as shipped in data/: readings (CSV) and true geometry (JSON)."""
    model = exp.result.model
    sc = model.scenario
    write_table(measurement_frame(model, exp.q), folder / "tetra2dof_demo.csv")
    records.write(
        folder / "tetra2dof_demo_truth.json",
        "geometry",
        geometry_dict(
            model,
            exp.g_true,
            sigma_a=sc["sigma_a"],
            sigma_s=sc["sigma_s"],
            seed=sc["seed"],
            poses=f"{sc['grid']}x{sc['grid']} grid over the actuator ranges",
        ),
    )


def text(exp: PaperExperiment) -> str:
    return exp.result.summary(exp.g_true) + "\n\n" + exp.verdict()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m redcal.studies.paper",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--out", type=Path, help="folder for the report and summary")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--write-data", action="store_true", help="rewrite the shipped data/ files")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    exp = run_experiment(args.seed)
    if not args.quiet:
        print(text(exp))
    if args.write_data:
        write_data(exp)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        from redcal.reports.html import write_report

        result, ident = exp.result.to_dict(), dict(exp.nominal.to_dict(), model="tetra2dof")
        records.write(args.out / "result.json", "result", result)
        records.write(args.out / "identify.json", "identify", ident)
        html = write_report(args.out / "report", result=result, identify=ident)
        if not args.quiet:
            print(f"wrote {html}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
