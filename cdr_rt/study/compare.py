"""The paper's study: each controller on a case, a table of metrics, and Fig. 1-style figures."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from cdr_rt.config import (
    CaseConfig,
    ControllerConfig,
    LoopConfig,
    OverrideError,
    RunConfig,
    SafetyConfig,
    apply_overrides,
    load_section,
    load_yaml,
    to_plain,
)
from cdr_rt.schema import ConfigError, Ctx, Issue, build
from cdr_rt.service import paths
from cdr_rt.study.figures import LABEL, gains_figure, study_figure, variants_figure
from cdr_rt.study.progress import progress, write
from cdr_rt.study.runner import StudyResult, simulate

# Kept for modules that still import it (faults, bench); new code calls paths.configs().
CONFIGS = paths.configs()
PAPER_CONTROLLERS = ("pid_nftsm", "wang_nftsm", "van_pid_nftsm")

Planned = tuple[str, str, RunConfig]            # controller name, variant name ('' if none), run


def controllers_in(folder: str | Path | None = None) -> list[str]:
    """The controller names `compare --controllers` accepts: the files in the controllers folder."""
    return sorted(p.stem for p in Path(folder or paths.config("controllers")).glob("*.yaml"))


def case_variants(case_path: Path, n: int) -> list[tuple[str, CaseConfig]]:
    """The case, or one case per value of each `variants` key (e.g. case 4's disturbance amplitudes)."""
    data, lines = load_yaml(case_path)
    case = load_section("case", case_path, n, data, lines)
    if not case.variants:
        return [("", case)]
    out = []
    base = {k: v for k, v in data.items() if k != "variants"}
    for key, values in case.variants.items():
        for v in values:
            try:
                d = apply_overrides(base, {key: v})
            except OverrideError as exc:
                raise ConfigError([Issue(str(case_path), f"variants.{key}", lines.get(("variants", key)),
                                         exc.msg)]) from None
            out.append((f"{key}={v}", load_section("case", case_path, n, d, {})))
    return out


def plan_case(case_path: str | Path, controllers: Sequence[str] = PAPER_CONTROLLERS,
              robot_path: str | Path | None = None, controllers_dir: str | Path | None = None,
              variant_controllers: Sequence[str] | None = ("pid_nftsm",)) -> list[Planned]:
    """Every run of a case, validated (no simulation yet): each controller, and for a case with
    variants, the proposed one per variant. Errors surface here, before any work."""
    robot = load_section("robot", robot_path or paths.config("robots", "paper_2dof_ideal.yaml"))   # the paper's sensor
    cdir = Path(controllers_dir or paths.config("controllers"))
    loop = build(LoopConfig, {"clock": "lockstep"}, Ctx("<defaults>", {}))
    safety = build(SafetyConfig, {}, Ctx("<defaults>", {}))
    variants = case_variants(Path(case_path), robot.n_joints)
    out = []
    for name in controllers:
        ctrl: ControllerConfig = load_section("controller", cdir / f"{name}.yaml", robot.n_joints)
        for vname, case in variants:
            if vname and variant_controllers is not None and name not in variant_controllers:
                continue
            out.append((name, vname, RunConfig(robot, ctrl, case, loop, safety, {"case": str(case_path)})))
    return out


def table(case_name: str, results: list[tuple[str, str, StudyResult]]) -> str:
    def j(v: Any, fmt: str = ".4f") -> str:
        if v is None:
            return "-"
        return "/".join(format(x, fmt) for x in v)

    head = (f"{'controller':<32} {'rms deg':>15} {'max deg':>15} {'rms>1s deg':>15} {'max>1s deg':>15} "
            f"{'max|tau| Nm':>15} {'gain final':>15} {'gain max':>15} {'max|u_hat|':>13} {'max|N-Nhat|':>13}")
    lines = [f"{case_name} ({LABEL}); values per joint", head, "-" * len(head)]
    for name, vname, res in results:
        m = res.metrics[0]
        label = name + (f" [{vname}]" if vname else "") + (" DIVERGED" if m["diverged"] else "")
        lines.append(f"{label:<32} {j(m['rms_deg']):>15} {j(m['max_deg']):>15} {j(m['rms_deg_after_1s']):>15} "
                     f"{j(m['max_deg_after_1s']):>15} {j(m['tau_max'], '.1f'):>15} {j(m['gain_final'], '.2f'):>15} "
                     f"{j(m['gain_max'], '.2f'):>15} {j(m['u_hat_max'], '.1f'):>13} {j(m['n_err_max'], '.1f'):>13}")
    return "\n".join(lines)


def metrics_json(results: list[tuple[str, str, StudyResult]]) -> dict[str, Any]:
    out: dict[str, Any] = {"label": LABEL}
    for name, vname, res in results:
        out[name + (f"@{vname}" if vname else "")] = res.metrics[0]
    return out


def write_figures(case_name: str, planned: Sequence[Planned], results: list[tuple[str, str, StudyResult]],
                  out_dir: Path, fmt: str = "png") -> list[Path]:
    """The case's figures: tracking, gains (with the laws' bounds), and the variants if any."""
    gains = {n: to_plain(r.controller.gains) for n, _, r in planned}
    base = [(n, r) for n, v, r in results if not v or v.endswith("=1.0")]
    written = [study_figure(case_name, base, out_dir / f"{case_name}.{fmt}")]
    if any(r.gain_name for _, r in base) or any(n == "van_pid_nftsm" for n, _ in base):
        written.append(gains_figure(case_name, base, out_dir / f"{case_name}_gains.{fmt}", gains))
    var = [(v, r) for n, v, r in results if v and n == "pid_nftsm"]
    if var:
        written.append(variants_figure(case_name, var, out_dir / f"{case_name}_variants.{fmt}"))
    return written


def compare_main(case_paths: Sequence[str], controllers: Sequence[str], out_dir: str | None,
                 json_path: str | None, robot: str | None, fmt: str = "png",
                 echo: Callable[[str], None] = write) -> int:
    """Plan every case first (so a bad file fails before any simulation), then run them under one bar."""
    plans = {cp: plan_case(cp, controllers, robot) for cp in case_paths}
    all_json = {}
    with progress(total=sum(len(p) for p in plans.values()), desc="compare", unit="run") as bar:
        for cp, planned in plans.items():
            case_name = Path(cp).stem
            results = []
            for name, vname, run in planned:
                bar.set_postfix_str(f"{case_name} {name}{' ' + vname if vname else ''}")
                results.append((name, vname, simulate(run, record=bool(out_dir))))
                bar.update()
            echo(table(case_name, results) + "\n")
            all_json[case_name] = metrics_json(results)
            if out_dir:
                od = Path(out_dir)
                od.mkdir(parents=True, exist_ok=True)
                written = write_figures(case_name, planned, results, od, fmt)
                (od / f"{case_name}.json").write_text(json.dumps(all_json[case_name], indent=1))
                (od / f"{case_name}.txt").write_text(table(case_name, results) + "\n")
                echo(f"wrote {', '.join(p.name for p in written)}, {case_name}.json and {case_name}.txt to {od}/")
    if json_path:
        data = all_json[Path(case_paths[0]).stem] if len(case_paths) == 1 else all_json
        Path(json_path).write_text(json.dumps(data, indent=1))
    return 0
