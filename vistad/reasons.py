"""Why the supervisor holds or stopped, in plain words, and what the operator must do.

The supervisor records a cause as ``(source, reason)``: ``("fri", "fri_timeout")``,
``("deadline", "3 consecutive deadline misses (budget 33.0 ms)")``. Those are machine codes,
right for logs and the recording; the operator needs a sentence and an action. This module is
the one mapping, used by the terminal panel, the dashboard (through the API snapshot), the
report and the final line, so the same cause reads the same everywhere.

    >>> explain("fri", "fri_timeout", state="HOLD", sticky=True).headline()
    'robot link lost (no FRI datagram within the timeout)'

Nothing here imports the loop: inputs are the plain strings of the status snapshot.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

# how each request is given outside the dashboard (docs/api.md has the curl equivalents)
CTL = {
    "resume": "`vistad ctl resume` or the dashboard's Resume",
    "acknowledge": "`vistad ctl acknowledge` (then arm and start again)",
    "start": "`vistad ctl start` or the dashboard's Start",
    "arm": "`vistad ctl arm` or the dashboard's Arm",
}


@dataclass(frozen=True, slots=True)
class Explanation:
    """One cause, explained. ``code`` is the stable machine code (``fri_timeout``,
    ``deadline_misses``); ``text`` says what happened; ``fix`` what removes the cause (may be
    empty); ``action`` what the operator does next given the state."""

    code: str
    source: str
    text: str
    fix: str
    action: str
    detail: str = ""

    def headline(self) -> str:
        return self.text

    def sentence(self) -> str:
        """``text`` + detail + fix + action, one line: what the panel and the dashboard show."""
        parts = [self.text + (f" ({self.detail})" if self.detail else "")]
        if self.fix:
            parts.append(self.fix)
        if self.action:
            parts.append(self.action)
        return ". ".join(p[:1].upper() + p[1:] for p in parts) + "."

    def to_json(self) -> dict[str, str]:
        return {"code": self.code, "source": self.source, "text": self.text, "fix": self.fix,
                "action": self.action, "detail": self.detail, "sentence": self.sentence()}


# (source prefix, reason regex) -> (code, text, fix). First match wins; the reason's own
# words are kept as the detail when the text does not already carry them.
_RULES: tuple[tuple[str, str, str, str, str], ...] = (
    ("fri", r"^fri_timeout", "fri_timeout", "robot link lost (no FRI datagram within the timeout)",
     "check the robot controller and the network cable; the link must be back before resuming"),
    ("fri", r"^fri_left_commanding", "fri_left_commanding", "robot left commanding mode (the FRI session on the controller stopped commanding)",
     "restart the FRI application on the robot's smartPAD so the session is commanding again"),
    ("fri", r"^fri_quality_low", "fri_quality_low", "robot link quality dropped below GOOD (datagrams late or lost)",
     "reduce the load on this computer or the network; wait for the quality to recover"),
    ("fri", r"^fri_command_invalid", "fri_command_invalid", "a command to the robot was unusable and was not sent",
     "check the log for the command; the last good command was held"),
    ("fri", r"^ik_failed", "ik_failed", "the arm cannot reach the commanded magnet pose (inverse kinematics failed)",
     "check [output.fri] base_from_twin and the magnet milestones"),
    ("fri", r"^joint_limit", "joint_limit", "the commanded pose needs a joint beyond its limit",
     "check the cell calibration and the workspace limits"),
    ("deadline", r"consecutive deadline misses", "deadline_misses", "the frame-to-command deadline was missed repeatedly",
     "lower the load, choose a faster detector, or raise [deadline] budget_ms"),
    ("stale", r"^no frame", "no_frames", "no image has arrived from the C-arm",
     "check the imaging source (pedal, cable, capture device)"),
    ("stale", r"", "stale_detection", "the robot has not been seen in the image recently",
     "check that the robot is in the field of view and the beam is on"),
    ("localizer", r"uncertain", "position_uncertain", "the robot's position on the vessel is uncertain",
     "wait for clear detections; check the image for a second dark object"),
    ("safety", r"", "command_refused", "a command was refused by the safety check and never sent",
     "check the [safety] limits against the plan"),
    ("actuation", r"stalled", "stalled", "the robot stopped making progress",
     "check the vessel for an obstruction and the magnet distance"),
    ("output", r"not ready", "output_not_ready", "the arm output is not ready (robot not commanding)",
     "start the FRI application on the robot"),
    ("output", r"submit raised", "output_error", "an output plugin failed while sending a command",
     "see the error in the log"),
    ("rotor", r"", "rotor_fault", "the magnet's rotor reported a fault",
     "check the rotor drive"),
    ("detector", r"consecutive failures", "detector_error", "the detector failed on several frames in a row",
     "see the error in the log"),
    ("localizer", r"consecutive failures", "localizer_error", "the localizer failed on several frames in a row",
     "see the error in the log"),
    ("source", r"", "source_fault", "the imaging source reported a fault", "check the imaging source"),
    ("shutdown", r"", "shutdown", "the daemon is shutting down", ""),
    ("stop", r"", "stopped", "stopped by the operator", ""),
)

# causes that clear by themselves (supervisor side: daemon.AUTO_CLEAR_SOURCES)
AUTO_CLEAR_CODES = {"deadline_misses", "no_frames", "stale_detection", "position_uncertain"}


def explain(source: str, reason: str, *, state: str = "HOLD", sticky: bool | None = None, hold_recovers: bool = True) -> Explanation:
    """The plain-words explanation of one cause.

    ``sticky``: the HOLD needs an explicit resume (the daemon marks such causes with
    "(resume to continue)"); None infers it from the reason text and the code.
    """
    reason = reason or ""
    if sticky is None:
        sticky = "(resume to continue)" in reason
    clean = reason.replace(" (resume to continue)", "").strip()
    code, text, fix = _slug(source, clean), _fallback_text(source, clean), ""
    detail = ""
    for prefix, pattern, c, t, f in _RULES:
        if (source == prefix or source.startswith(prefix + ".")) and re.search(pattern, clean):
            code, text, fix = c, t, f
            detail = "" if clean.startswith(c) else clean  # a bare code adds nothing
            break
    if state == "SAFE_STOP":
        action = f"Acknowledge: {CTL['acknowledge']}"
    elif state == "HOLD":
        if sticky or not hold_recovers or code not in AUTO_CLEAR_CODES:
            action = f"Resume when fixed: {CTL['resume']}"
        else:
            action = f"Resumes by itself when this clears (or {CTL['resume']})"
    else:
        action = ""
    return Explanation(code, source, text, fix, action, detail)


def split_reason(reason: str) -> tuple[str, str]:
    """``"fri: fri_timeout"`` (a transition's reason) -> ``("fri", "fri_timeout")``."""
    source, sep, rest = (reason or "").partition(": ")
    if not sep:
        return "", reason or ""
    return source, rest


def explain_transition(reason: str, state: str) -> Explanation:
    """A supervisor transition's reason string (``"source: reason"``) explained."""
    source, rest = split_reason(reason)
    return explain(source, rest, state=state)


def explain_status(status: dict) -> list[Explanation]:
    """Every current cause in a status snapshot (``state``, ``reason``, ``hold_causes``): the
    hold causes in HOLD, the latched cause in SAFE_STOP, nothing otherwise."""
    state = status.get("state")
    if state == "HOLD":
        causes = status.get("hold_causes") or {}
        if causes:
            return [explain(s, r, state="HOLD") for s, r in causes.items()]
        return [explain_transition(status.get("reason") or "", "HOLD")]
    if state == "SAFE_STOP":
        return [explain_transition(status.get("reason") or "", "SAFE_STOP")]
    return []


def _slug(source: str, reason: str) -> str:
    head = reason.split(" ")[0] if reason else source
    s = re.sub(r"[^a-z0-9]+", "_", (head if re.fullmatch(r"[a-z]+(_[a-z0-9]+)+", head or "") else source).lower()).strip("_")
    return s or "unknown"


def _fallback_text(source: str, reason: str) -> str:
    return f"{source}: {reason}" if source else (reason or "unknown cause")


__all__ = ["Explanation", "explain", "explain_status", "explain_transition", "split_reason", "CTL"]
