"""The mass report in one line for people: ``0.251 kg ± 0.002 · settled · full can (p 0.98)``."""

from __future__ import annotations

from armscale.shared.schemas.report import MassReport

_INVALID_BECAUSE = {
    "none": "no estimate yet",
    "settling": "gathering data",
    "ill_conditioned": "cannot weigh at this pose (the object's weight hardly loads the joints)",
    "uncertain": "too uncertain to report",
    "speed_gate": "arm too fast to weigh",
    "theta_threshold": "pose too close to singular for the paper's formula",
    "friction_band": "the servos' gearbox friction hides it",
    "friction_mismatch": "no mass explains the torques (are the servos the deployment's?)",
    "uncalibrated": "the servos' torque constants are only known to the datasheet's tolerance (calibrate them)",
    "friction_unmodelled": "no identified friction model for these servos, only a datasheet band",
    "weighing": "weighing gesture under way",
}

_STATE_TEXT = {
    "settled": "settled",
    "estimating": "estimating, not settled yet",
    "moving": "arm moving",
    "no_object": "empty gripper",
}


def explain_state(report: MassReport) -> str:
    """What ``state`` (and, when invalid, ``estimate_reason``) means, in words."""
    if report.state in ("invalid", "uncertain"):
        because = _INVALID_BECAUSE.get(report.estimate_reason, report.estimate_reason)
        return ("no valid estimate: " if report.state == "invalid" else "uncertain: ") + because
    text = _STATE_TEXT[report.state]
    if report.state == "moving" and report.from_settled:
        text += ", last settled value"
    if report.stale:
        text += " (stale: from before an estimator outage)"
    return text


def human_line(report: MassReport) -> str:
    """Mass rounded to the gram with its σ, the state explained, and the catalog object it most likely is."""
    parts = []
    if report.mass_kg is not None:
        sigma = "" if report.std_kg is None else f" ± {report.std_kg:.3f}"
        parts.append(f"{report.mass_kg:.3f} kg{sigma}")
    elif report.low_kg is not None:
        parts.append(f"{report.low_kg:.3f} kg or more" if report.high_kg is None
                     else f"between {report.low_kg:.3f} and {report.high_kg:.3f} kg")
    elif report.last_settled_kg is not None:
        parts.append(f"last settled {report.last_settled_kg:.3f} kg")
    parts.append(explain_state(report))
    if report.catalog_match is not None and report.mass_kg is not None:
        probability = "" if report.catalog_probability is None else f" (p {report.catalog_probability:.2f})"
        parts.append(f"{report.catalog_match}{probability}")
    return " · ".join(parts)
