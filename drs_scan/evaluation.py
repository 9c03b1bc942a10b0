"""``drs eval``: the campaign that reproduces the seed paper's evaluation on the digital twin.

For each sample it runs closed-loop trials (approach + scan) from randomised start poses on
randomised lines (default counts as the seed: 12, 10, 15, 25), five hand-held passes for the
manual baseline, and compares the spectra (manual vs automatic); then the height-compensation-
off ablation and the Jacobian comparison (analytic and KMeans-LLS on the same start poses as
GMM-LLS). Everything is scored with simulation truth (:mod:`drs_scan.trials`). The result is the
JSON of the issue (``samples.<sample>.{...}``) and Markdown tables with the seed's values beside.

Each configuration (default, ablation, each estimator) runs on a freshly launched system
(supervisord, services as processes); the spectra come from the bus during the campaign. A
service that crashes mid-campaign is restarted by supervisord; the trial or hand-held pass it
cut short is run again once every service is back (:meth:`System.recover`), and the JSON says
so (``system_errors`` in the trial rows, ``incidents`` per sample). A campaign that cannot go on
keeps what it measured: the sample cut short is written with its finished trials and
``aborted``. What the scoring lacks is counted too: ``missed_messages`` (key → messages
published that never reached the campaign: truth, robot state and servo status during the
trials, spectra during the whole sample) in each trial row, summed per sample and configuration.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import Inbox, ZenohBus
from common.config import load_config
from common.keys import Keys
from common.schemas import Spectrum
from services.servo.config import ServoConfig
from services.spectro.analysis import AnalysisError, compare

from . import launch
from .client import ClientError, SystemClient
from .trials import SweepConfig, TrialConfig, TrialRecord, TrialsAborted, plan_sweeps, run_trials, summary

log = logging.getLogger(__name__)

SAMPLES = ("liver_phantom", "stomach_phantom", "rump_steak", "lamb_liver")
SEED_TRIALS = {"liver_phantom": 12, "stomach_phantom": 10, "rump_steak": 15, "lamb_liver": 25}
# The seed's results (Deng et al. 2025; REFERENCE.md): Table I (tracking, speed) and Table II (spectra).
SEED_TABLE_I = {  # tip mean, light mean, tip p90, light p90 (px), speed mean, std (mm/s)
    "liver_phantom": (4.97, 3.21, 9.75, 6.65, 6.04, 0.84),
    "stomach_phantom": (2.62, 3.60, 4.68, 7.12, 5.00, 0.69),
    "rump_steak": (2.96, 3.31, 5.96, 6.25, 4.66, 0.69),
    "lamb_liver": (3.56, 3.74, 6.88, 6.42, 4.41, 0.75),
}
SEED_TABLE_II = {  # RMSE ×1e-3, angle, σ_M ×1e-2, σ_A ×1e-2
    "liver_phantom": (0.542, 0.229, 2.36, 2.29),
    "stomach_phantom": (1.288, 0.073, 0.98, 1.07),
    "rump_steak": (2.108, 0.119, 3.32, 3.35),
    "lamb_liver": (4.406, 0.222, 3.51, 3.32),
}
JACOBIAN_MODELS = {"analytic": "models/jacobian/analytic.npz", "kmeans-lls": "models/jacobian/kmeans_lls.npz",
                   "gmm-lls": "models/jacobian/gmm_lls.npz"}
"""The shipped model of each estimator (``models/jacobian``; servo refuses a file of another method)."""
SEED_APPROACH = {"approach_time_s_median": 3.73, "approach_time_s_p90": 5.13, "approach_end_px": 1.29,
                 "success_rate": 0.85, "height_compensation_off_failures": "10/10"}


@dataclass
class EvalConfig:
    """The campaign (``drs eval --help``). ``trials`` = 0 uses the seed's count per sample."""

    samples: list[str] = field(default_factory=lambda: list(SAMPLES))
    trials: int = 0
    seed: int = 0
    manual_passes: int = 5
    ablation_trials: int = 10
    jacobian_trials: int = 10
    jacobian_methods: list[str] = field(default_factory=lambda: ["analytic", "kmeans-lls"])
    perception: str = "real"  # "real" (trained networks) or "oracle" (truth + noise, for servo work)
    real_time_factor: float = 0.0
    run_dir: str = "runs/eval"
    ports: dict[str, int] = field(default_factory=dict)
    """Zenoh listen port per service (empty: free ports, new for each configuration: the last
    configuration's ports may still be held while its processes exit)."""
    trial: TrialConfig = field(default_factory=TrialConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    """The hand-held passes of the manual baseline."""

    def trials_for(self, sample: str) -> int:
        return self.trials or SEED_TRIALS.get(sample, 10)


def servo_config(servo_set: Sequence[str] = ()) -> ServoConfig:
    """servo's deployed configuration with ``--set`` overrides (what the launched servo runs)."""
    return load_config(ServoConfig, launch.DEPLOY / "servo.yaml", list(servo_set))


def h_star_of(servo: ServoConfig, sample: str) -> float:
    """Settle height servo uses on ``sample`` (mm)."""
    return float(servo.mixer.tuning_for(sample).h_star_mm)


class System:
    """One launched system for the campaign (context manager: shut down on exit)."""

    def __init__(self, cfg: EvalConfig, name: str, servo_args: str = "") -> None:
        perception = "perception" if cfg.perception == "real" else "oracle"
        lcfg = launch.load_launch_config()
        lcfg.run_dir = str(Path(cfg.run_dir) / name)
        lcfg.services = ["robot_io", perception, "servo", "spectro", "recorder"]
        lcfg.ports = dict(cfg.ports) if cfg.ports else launch.free_ports()  # never the last system's
        robot_args = f"--set real_time_factor={cfg.real_time_factor}"
        if cfg.perception != "real":
            robot_args += " --set scene.enabled=false --set wrist.enabled=false"
        lcfg.extra_args = {"robot_io": robot_args, "servo": servo_args}
        self.lcfg = lcfg
        self.name = name

    def __enter__(self) -> System:
        self.sup = launch.up(self.lcfg)
        self.bus = ZenohBus(launch.client_bus_config(self.lcfg))
        self.client = SystemClient(self.bus, Keys())
        self.spectra: Inbox = self.bus.subscribe(Keys().spectrum, capacity=200_000)
        programs = launch.program_states(self.sup)
        self.pids = {s: programs.get(s, ("", None))[1] or 0 for s in self.lcfg.services}
        self.client.spectro("calibrate", kind="dark")
        self.client.spectro("calibrate", kind="white")
        return self

    def recover(self) -> str:
        """Wait until every service runs again with its token on the bus (supervisord restarts a
        crashed one); say which were restarted. A restarted spectro reloads its calibration from
        disk; a restarted twin starts on its default sample (the caller selects it again)."""
        pids = launch.wait_running(self.sup, self.bus, Keys(), self.lcfg.services, self.lcfg.ready_timeout_s)
        restarted = [f"{s} restarted (pid {self.pids[s]} -> {pid})" for s, pid in pids.items() if pid != self.pids[s]]
        self.pids = pids
        found = "; ".join(restarted) or "every service still running"
        log.warning("%s: %s", self.name, found)
        return found

    def spectra_missed(self) -> int:
        """Spectra published so far that never reached the campaign (gaps in spectro's ``seq``)."""
        return self.client.decoder.missed[Keys().spectrum]

    def take_spectra(self) -> list[Spectrum]:
        """Every spectrum received since the last call."""
        out = []
        for rx in self.spectra.drain():
            sp = self.client.decoder.decode(rx.key, rx.payload, Spectrum)
            if sp is not None:
                out.append(sp)
        return out

    def __exit__(self, *exc: object) -> None:
        self.bus.close()
        self.sup.shutdown()


def manual_passes(sys_: System, sample: str, cfg: EvalConfig, incidents: list[str]) -> list[Spectrum]:
    """The hand-held baseline: ``manual_passes`` operator passes, each a sweep over the region of
    the trials' lines (:func:`~drs_scan.trials.plan_sweeps`), following the surface. Returns the
    spectra taken on ``sample`` meanwhile. A pass the system stopped answering in is run again
    (once per pass) after :meth:`System.recover`, its spectra dropped; what happened is appended
    to ``incidents``."""
    client = sys_.client
    centre = client.robot("sample", id=sample)["tip_pos_m"][:2]
    spectra: list[Spectrum] = []
    for i, path in enumerate(plan_sweeps((centre[0], centre[1]), cfg.manual_passes, cfg.sweep)):
        for attempt in range(1 + cfg.trial.system_retries):
            try:
                _hand_held_pass(client, sample, path, cfg.seed + 1000 + i, cfg.real_time_factor)
                break
            except ClientError as exc:
                if attempt == cfg.trial.system_retries:
                    raise
                sys_.take_spectra()  # the cut-short pass's
                found = sys_.recover()
                client.robot("sample", id=sample)
                incidents.append(f"manual pass {i}: {exc} (recovery: {found})")
        spectra += [s for s in sys_.take_spectra() if s.sample_id == sample]
    return spectra


def _hand_held_pass(client: SystemClient, sample: str, path: list[tuple[float, float]], seed: int,
                    real_time_factor: float) -> None:
    """One operator pass along ``path`` (world x, y in m) from 10 mm above its start; returns when
    robot_io's hand-held model has finished it."""
    client.robot("place", x_m=path[0][0], y_m=path[0][1], height_mm=10.0)
    run = client.robot("handheld", path=[list(q) for q in path], seed=seed)
    deadline = time.monotonic() + 60 + 20 * float(run["duration_s"]) / max(real_time_factor or 0.2, 0.05)
    while client.robot("status")["handheld"].get("active"):
        if time.monotonic() > deadline:
            raise ClientError(f"hand-held pass on {sample} did not finish")
        time.sleep(0.5)
    log.info("hand-held pass (seed %d) on %s done: %.1f s of robot time, %.1f s scanning", seed, sample,
             run["duration_s"], run["scan_s"])


def spectra_figures(manual: list[Spectrum], auto: list[Spectrum]) -> dict[str, Any]:
    """Table II figures of one sample in the seed's units (RMSE ×1e-3, σ ×1e-2)."""
    try:
        (res,) = compare(manual, auto, manual_stage="manual", auto_stage="scan", manual_fallback=False)
    except (AnalysisError, ValueError) as exc:
        return {"error": str(exc)}
    return {"rmse": res.rmse * 1e3, "angle": res.angle_deg, "sigma_manual": res.sigma_manual * 1e2,
            "sigma_auto": res.sigma_auto * 1e2, "rmse_l2": res.rmse_l2 * 1e3, "n_channels": res.n_channels,
            "n_manual": res.n_manual, "n_auto": res.n_auto,
            "intensity_pct_manual": res.intensity_pct_manual, "intensity_pct_auto": res.intensity_pct_auto}


def _trial_config(cfg: EvalConfig, trials: int) -> TrialConfig:
    """The campaign's trial settings with ``trials`` trials (plans drawn with the campaign's seed)."""
    return TrialConfig(**{**cfg.trial.__dict__, "trials": trials, "seed": cfg.seed})


def _block(records: list[TrialRecord], incidents: Sequence[str] = (), missed_spectra: int = 0) -> dict[str, Any]:
    """Summary of ``records`` with what the system survived on them (and ``incidents`` besides)
    and the messages that never reached the campaign (``missed_spectra``: on the spectrum key)."""
    block = summary(records)
    block["incidents"] = [e for r in records for e in r.system_errors] + list(incidents)
    missed = sum((Counter(r.missed_messages) for r in records), Counter({Keys().spectrum: missed_spectra}))
    block["missed_messages"] = {key: n for key, n in missed.items() if n}
    return block


def _scan_spectra(spectra: list[Spectrum], records: list[TrialRecord]) -> list[Spectrum]:
    """The spectra of the trials in ``records`` (not of attempts the system cut short)."""
    lines = {r.plan.line_id for r in records}
    return [s for s in spectra if s.line_id in lines]


def _sample(sys_: System, sample: str, cfg: EvalConfig, servo: ServoConfig) -> dict[str, Any]:
    """One sample of the main configuration: trials, then the hand-held passes, then Table II."""
    tcfg = _trial_config(cfg, cfg.trials_for(sample))
    incidents: list[str] = []
    missed_before = sys_.spectra_missed()

    def block(records: list[TrialRecord], spectra: dict[str, Any]) -> dict[str, Any]:
        return {**_block(records, incidents, sys_.spectra_missed() - missed_before), "spectra": spectra}

    def aborted(records: list[TrialRecord], exc: Exception, what: str) -> CampaignAborted:
        return CampaignAborted(str(exc), sample, {**block(records, {"error": what}), "aborted": str(exc)})

    try:
        records = run_trials(sys_.client, sample, tcfg, h_star_mm=h_star_of(servo, sample), recover=sys_.recover)
    except TrialsAborted as exc:
        raise aborted(exc.records, exc, "no manual passes: the trials were cut short") from exc
    auto = _scan_spectra([s for s in sys_.take_spectra() if s.sample_id == sample], records)
    try:
        manual = manual_passes(sys_, sample, cfg, incidents)
    except ClientError as exc:
        raise aborted(records, exc, f"manual passes cut short: {exc}") from exc
    return block(records, spectra_figures(manual, auto))


def _spread_trials(cfg: EvalConfig, servo: ServoConfig, name: str, servo_args: str,
                   n_of: Callable[[int], int]) -> dict[str, Any]:
    """A configuration of servo (ablation, an estimator) on a fresh system: ``n_of(i)`` trials on
    the i-th sample, the first of that sample's plans (the same start poses as the main run).
    The summary of the trials run; with ``aborted`` when the system could not be recovered."""
    records: list[TrialRecord] = []
    aborted = ""
    with System(cfg, name, servo_args) as sys_:
        for i, sample in enumerate(cfg.samples):
            try:
                records += run_trials(sys_.client, sample, _trial_config(cfg, n_of(i)),
                                      h_star_mm=h_star_of(servo, sample), recover=sys_.recover)
            except TrialsAborted as exc:
                records += exc.records
                aborted = f"{sample}: {exc}"
                break
    block = _block(records)
    if aborted:
        block["aborted"] = aborted
    return block


class CampaignAborted(ClientError):
    """The system stopped answering beyond recovery on ``sample``; ``block`` is what it measured."""

    def __init__(self, message: str, sample: str, block: dict[str, Any]) -> None:
        super().__init__(f"{sample}: {message}")
        self.sample = sample
        self.block = block
        self.result: dict[str, Any] = {}
        """The campaign's result up to here (set by :func:`run_campaign`)."""


def _configurations(cfg: EvalConfig) -> list[tuple[str, str, Callable[[int], int]]]:
    """The servo configurations after the main run: (name, servo arguments, trials on the i-th
    sample) for the height-compensation-off ablation and each other Jacobian estimator."""
    configs: list[tuple[str, str, Callable[[int], int]]] = []
    n = len(cfg.samples)
    if cfg.ablation_trials:
        configs.append(("ablation", "--set mixer.height_compensation=false",
                        lambda i: cfg.ablation_trials // n + (i < cfg.ablation_trials % n)))
    for method in cfg.jacobian_methods if cfg.jacobian_trials else []:
        configs.append((f"jacobian-{method}", f"--set jacobian.method={method} "
                        f"--set jacobian.model_path={JACOBIAN_MODELS.get(method, '')}",
                        lambda _i: max(1, cfg.jacobian_trials // n)))
    return configs


def run_campaign(cfg: EvalConfig, progress: Callable[[dict[str, Any]], object] | None = None) -> dict[str, Any]:
    """Run the whole campaign; returns the result mapping (see the module docstring).
    ``progress`` is called with the result so far after each sample and configuration (the CLI
    writes it out: a campaign cut short keeps what it measured)."""
    report = progress or (lambda _result: None)
    servo = servo_config()
    result: dict[str, Any] = {"config": {"samples": cfg.samples, "seed": cfg.seed, "perception": cfg.perception,
                                         "trials": {s: cfg.trials_for(s) for s in cfg.samples}},
                              "samples": {}, "ablation": {}, "jacobian": {},
                              "seed_paper": {"table_i": SEED_TABLE_I, "table_ii": SEED_TABLE_II,
                                             "approach": SEED_APPROACH}}
    try:
        with System(cfg, "main") as sys_:
            for sample in cfg.samples:
                try:
                    result["samples"][sample] = _sample(sys_, sample, cfg, servo)
                except CampaignAborted as exc:
                    result["samples"][sample] = exc.block
                    raise
                log.info("%s: success %.0f%%", sample, 100 * result["samples"][sample]["success_rate"])
                report(result)
        for name, servo_args, n_of in _configurations(cfg):
            block = _spread_trials(cfg, servo, name, servo_args, n_of)
            if name == "ablation":
                result["ablation"] = block
            else:
                result["jacobian"][name.removeprefix("jacobian-")] = block
            if "aborted" in block:
                raise CampaignAborted(block["aborted"], name, block)
            report(result)
    except CampaignAborted as exc:
        result["aborted"] = str(exc)
        exc.result = result
        report(result)
        raise
    gmm_rows = [r for s in result["samples"].values() for r in s["rows"]]
    result["jacobian"]["gmm-lls"] = {"success_rate": float(np.mean([r["success"] for r in gmm_rows]))
                                     if gmm_rows else float("nan"), "trials": len(gmm_rows)}
    return result


def _f(v: Any, d: int = 2) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{d}f}"


def tables(result: dict[str, Any]) -> str:
    """The seed's tables with our values beside (Markdown)."""
    out = ["## Table I: scan tracking error (px) and Cartesian speed (mm/s) — ours / seed", "",
           "| sample | trials | success | P mean | L mean | P p90 | L p90 | speed mean | speed std |",
           "|---|---|---|---|---|---|---|---|---|"]
    for sample, b in result["samples"].items():
        seed1 = SEED_TABLE_I.get(sample, (float("nan"),) * 6)
        te, sp = b["track_err_px"], b["speed_mm_s"]
        ours1 = (te["tip"]["mean"], te["light"]["mean"], te["tip"]["p90"], te["light"]["p90"], sp["mean"], sp["std"])
        cells = " | ".join(f"{_f(o)} / {_f(s)}" for o, s in zip(ours1, seed1, strict=True))
        out.append(f"| {sample} | {b['trials']} | {_f(100 * b['success_rate'], 0)} % | {cells} |")
    out += ["", "## Approach — ours (seed: median 3.73 s, p90 5.13 s, end point < 1.29 px, height ≤ 1 mm)", "",
            "| sample | time median (s) | time p90 (s) | end point median / max (px) | height err median / max (mm) |",
            "|---|---|---|---|---|"]
    for sample, b in result["samples"].items():
        at, ae, ah = b["approach_time_s"], b["approach_end_px"], b["approach_height_err_mm"]
        out.append(f"| {sample} | {_f(at['median'])} | {_f(at['p90'])} | {_f(ae['median'])} / {_f(ae['max'])} | "
                   f"{_f(ah['median'])} / {_f(ah['max'])} |")
    out += ["", "## Table II: spectra, manual vs automatic — ours / seed", "",
            "RMSE per channel (ours over the spectrometer's channels); ‖Δ‖₂ = the same difference as a norm "
            "(RMSE × √channels), beside the seed's RMSE read that way (the reading its angles fit, in degrees: "
            "docs/evaluation.md).", "",
            "| sample | RMSE ×1e-3 | angle (°) | σ_M ×1e-2 | σ_A ×1e-2 | σ_A < σ_M | ‖Δ‖₂ ×1e-3 |",
            "|---|---|---|---|---|---|---|"]
    for sample, b in result["samples"].items():
        sp, seed = b["spectra"], SEED_TABLE_II.get(sample, (float("nan"),) * 4)
        if "error" in sp:
            out.append(f"| {sample} | {sp['error']} | | | | | |")
            continue
        ours = (sp["rmse"], sp["angle"], sp["sigma_manual"], sp["sigma_auto"])
        cells = " | ".join(f"{_f(o, 3)} / {_f(s, 3)}" for o, s in zip(ours, seed, strict=True))
        l2 = f"{_f(sp.get('rmse_l2'), 2)} / {_f(seed[0], 3)}"
        out.append(f"| {sample} | {cells} | {'yes' if sp['sigma_auto'] < sp['sigma_manual'] else 'no'} | {l2} |")
    if result.get("ablation"):
        ab = result["ablation"]
        out += ["", f"## Height compensation off: {ab['trials']} trials, success {_f(100 * ab['success_rate'], 0)} % "
                "(seed: 10/10 failed)", ""] + [f"- {r}" for r in ab.get("failures", [])]
    if result.get("jacobian"):
        out += ["", "## Jacobian estimators (same start poses)", "", "| method | trials | success |", "|---|---|---|"]
        for method, b in result["jacobian"].items():
            out.append(f"| {method} | {b['trials']} | {_f(100 * b['success_rate'], 0)} % |")
    return "\n".join(out + _incidents(result)) + "\n"


def _incidents(result: dict[str, Any]) -> list[str]:
    """Markdown lines on what the system survived (trials and passes run again), on messages that
    never reached the campaign and on where it stopped; none when nothing happened."""
    blocks = list(result["samples"].items())
    blocks += [("ablation", result["ablation"])] if result.get("ablation") else []
    blocks += [(f"jacobian {m}", b) for m, b in result.get("jacobian", {}).items()]
    items = [f"- {name}: {e}" for name, b in blocks for e in b.get("incidents", [])]
    lost = [f"- {name}: {n} on `{key}`" for name, b in blocks for key, n in sorted(b.get("missed_messages", {}).items())
            if n]
    if not items and not lost and not result.get("aborted"):
        return []
    out = ["", "## System incidents", ""]
    if items:
        out += ["Run again after the system stopped answering (its services back under supervisord):", ""] + items
    if lost:
        out += ([""] if items else []) + ["Published but never received by the campaign (the scores and Table II "
                                          "lack them):", ""] + lost
    if result.get("aborted"):
        out += ["", f"**The campaign stopped**: {result['aborted']}. The tables hold what it measured before."]
    return out


def write_outputs(result: dict[str, Any], json_path: str | None, report_dir: str | None) -> str:
    """Write the JSON and the Markdown tables; return the tables."""
    text = tables(result)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(result, indent=2, default=json_default) + "\n")
    if report_dir:
        Path(report_dir).mkdir(parents=True, exist_ok=True)
        (Path(report_dir) / "eval.md").write_text("# drs eval\n\n" + text)
    return text


def json_default(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return str(v)


__all__ = ["CampaignAborted", "EvalConfig", "run_campaign", "tables", "write_outputs"]
