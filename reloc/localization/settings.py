"""The query settings a caller may choose, with their ranges, without importing the pipeline.

``QUERY_SETTINGS`` is the one list of the ``LocalizeConfig`` fields that a user sets
per run: ``reloc query``/``reloc evaluate`` build their options from it, and
``reloc serve`` accepts exactly these names per request (form fields or query
parameters) and checks the same ranges, so the two cannot drift apart.
``ransac_px`` sets both the PnP and the homography RANSAC thresholds. The retrieval
mode is not among them: it decides what is loaded (the index), so a service fixes it
at start.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from reloc.localization.localize import LocalizeConfig


class SettingError(ValueError):
    """A setting that is unknown, of the wrong type or out of its range; ``name`` is it."""

    def __init__(self, name: str, message: str):
        super().__init__(f"{name}: {message}")
        self.name = name
        self.message = message


@dataclass(frozen=True)
class Setting:
    """One setting: its type, its range (``low_open``: the low bound excluded), default, help."""

    kind: type  # int, float or bool
    default: Any
    help: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False

    def describe(self) -> str:
        if self.kind is bool:
            return "true or false"
        lo = "" if self.low is None else f"{'>' if self.low_open else '>='} {self.low:g}"
        hi = "" if self.high is None else f"<= {self.high:g}"
        return f"{self.kind.__name__} " + " and ".join(s for s in (lo, hi) if s)

    def parse(self, name: str, value: Any) -> Any:
        """``value`` (a string from a form or a query string, or a JSON value) as this
        setting's type, checked against the range. Raises ``SettingError``."""
        text = str(value).strip()
        if self.kind is bool:
            if isinstance(value, bool):
                return value
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise SettingError(name, f"{text!r} is not true or false")
        try:
            if isinstance(value, bool):
                raise ValueError
            number = self.kind(text)
        except ValueError:
            raise SettingError(name, f"{text!r} is not {self.describe()}") from None
        if self.kind is float and not math.isfinite(number):
            raise SettingError(name, f"{text!r} is not a finite number")
        if (self.low is not None and (number < self.low or (self.low_open and number == self.low))
                or self.high is not None and number > self.high):
            raise SettingError(name, f"{text} is out of range ({self.describe()})")
        return number


QUERY_SETTINGS: dict[str, Setting] = {
    "top_k": Setting(int, 5, "Candidate views verified geometrically.", 1, 100),
    "ratio": Setting(float, 0.8, "Lowe ratio of the Hamming matching.", 0.0, 1.0,
                     low_open=True),
    "mutual": Setting(bool, False, "Require mutual nearest neighbours."),
    "min_matches": Setting(int, 15, "Matches a candidate needs to be verified.", 4),
    "min_inliers": Setting(int, 50, "Distinct inlier keypoints (over the local map) to accept "
                           "a pose.", 4),
    "min_match_ratio": Setting(float, 0.0, "Seed paper's rule: no match below this fraction "
                               "of matched keypoints (0=off).", 0.0, 1.0),
    "ransac_px": Setting(float, 3.0, "PnP and homography RANSAC threshold in pixels.", 0.0,
                         50.0, low_open=True),
    # (= localize.MAX_POSITION_STD_M, 5 cm / sqrt(chi-square 3 dof at 95 %); this module
    # imports nothing of the pipeline)
    "max_position_std_m": Setting(float, 0.05 / math.sqrt(7.815),
                                  "Largest 1-sigma of the camera centre (m) to accept a pose.",
                                  0.0, 100.0, low_open=True),
}


def parse_settings(raw: Mapping[str, Any]) -> dict[str, Any]:
    """Checked values of the settings in ``raw`` (names of ``QUERY_SETTINGS``).
    Raises ``SettingError`` for an unknown name or a bad value."""
    out = {}
    for name, value in raw.items():
        setting = QUERY_SETTINGS.get(name)
        if setting is None:
            raise SettingError(name, "unknown setting (known: " + ", ".join(QUERY_SETTINGS)
                               + ")")
        out[name] = setting.parse(name, value)
    return out


def apply_settings(base: LocalizeConfig, settings: Mapping[str, Any]) -> LocalizeConfig:
    """``base`` with ``settings`` (checked values, names of ``QUERY_SETTINGS``) applied."""
    import dataclasses

    fields = dict(settings)
    if "ransac_px" in fields:
        px = fields.pop("ransac_px")
        fields.update(pnp_ransac_px=px, homography_ransac_px=px)
    return dataclasses.replace(base, **fields)


def config_from_settings(settings: Mapping[str, Any], retrieval: str = "index"
                         ) -> LocalizeConfig:
    """A ``LocalizeConfig`` with ``retrieval`` and ``settings`` applied to the defaults
    (``LocalizeConfig``'s defaults are the ``default`` of each ``QUERY_SETTINGS``)."""
    from reloc.localization.localize import LocalizeConfig

    return apply_settings(LocalizeConfig(retrieval=retrieval), settings)
