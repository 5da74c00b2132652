"""A study's config: what the paper did by default, a `scale` for smaller runs, and `--quick`.

A config is a JSON (or TOML) file of the fields below; every field has the paper's value (or, where the
paper gives none, the value named beside it), so ``{"kind": "speed"}`` is the full-size speed study and
``{"kind": "speed", "scale": 0.1}`` the same study with a tenth of the data. `quick_config` is the small
config of ``--quick``: the same steps and tables with tiny datasets and few laps. The config is written into
every report (``config.json``), and each step's parameters are cut from it, so changing one field
recomputes only the steps that read it.

`load_config(path)` and `parse_config(dict)` raise StudyConfigError naming the field.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from drivelab.core.runs import DEFAULT_COMPUTE_MS
from drivelab.core.variance import variance_sources, variance_text
from study.errors import StudyConfigError

HZ = 20.0  # the paper's recording rate: one label-shift step is 50 ms
Positive = Annotated[float, Field(gt=0.0)]
Frames = Annotated[int, Field(ge=20, le=2_000_000)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class TrainSettings(_Model):
    """Optimisation of every model a study trains (the trainer's defaults are the paper's, Donkey's)."""

    max_epochs: Annotated[int, Field(ge=1, le=1000)] = 100
    patience: Annotated[int, Field(ge=1, le=1000)] = 5
    batch_size: Annotated[int, Field(ge=1, le=4096)] = 128
    learning_rate: Annotated[float, Field(gt=0.0, le=1.0)] = 1e-3
    device: str = "auto"  # CUDA where present; the numbers of a seed then differ from a CPU run's


class _Common(_Model):
    track: Annotated[str, Field(min_length=1, max_length=64)] = "tartu17"
    seed: Annotated[int, Field(ge=0, lt=2**31)] = 0
    variance: str = "all"  # the simulator's lab variance (drivelab.core.variance): all, none or a list
    scale: Annotated[float, Field(gt=0.0, le=10.0)] = 1.0  # multiplies every dataset size and lap count
    compute_ms: Annotated[float, Field(ge=0.0, le=1000.0)] = DEFAULT_COMPUTE_MS  # the Pi 4's 24 ms
    train: TrainSettings = Field(default_factory=TrainSettings)
    threads: Annotated[int, Field(ge=1, le=256)] = 1  # per step; part of what makes a seed's numbers repeat

    @field_validator("variance")
    @classmethod
    def _variance(cls, v: str) -> str:
        return variance_text(variance_sources(v))

    def frames(self, n: int) -> int:
        """A dataset size after `scale` (at least one second of driving)."""
        return max(int(HZ), math.ceil(n * self.scale))

    def laps(self, n: int) -> int:
        """A lap count after `scale` (at least one)."""
        return max(1, math.ceil(n * self.scale))


class SpeedRegime(_Model):
    """One of the speed study's two speeds: the lap time it is driven at and how much data is kept."""

    lap_time_s: Positive  # the paper's mean lap time at this speed
    lap_time_sd_s: Annotated[float, Field(ge=0.0)]  # and its standard deviation
    frames: Frames  # frames kept after cleaning (the paper's dataset size)


class TeacherModelSettings(_Model):
    """The first-generation teacher: a single-frame model trained on the simulator's expert at several speeds,
    with no speed input, which then drives the collection (the paper's "teacher-agent")."""

    speeds_m_s: Annotated[
        list[Annotated[float, Field(gt=0.05, le=6.0)]], Field(min_length=1, max_length=8)
    ] = [
        0.6,
        0.85,
        1.1,
        1.3,
    ]  # spanning both regimes (slow 0.68, fast 1.12 m/s) and beyond: chosen, the paper gives none
    frames_per_speed: Frames = 6000  # chosen: about a third of a regime's dataset per speed


class RecoverySettings(_Model):
    """Recovery data by noise injection during collection (after DART): the steering servo wanders by an
    Ornstein-Uhlenbeck process of `sd_deg` and `tau_s` while the driver's own clean command is recorded as the
    label, so the data holds the driver bringing the car back. Chosen values; the paper's data had none."""

    sd_deg: Annotated[float, Field(gt=0.0, le=20.0)] = 3.0
    tau_s: Annotated[float, Field(gt=0.0, le=10.0)] = 0.5


def _default_speeds() -> dict[Literal["slow", "fast"], SpeedRegime]:
    return {
        "slow": SpeedRegime(lap_time_s=24.25, lap_time_sd_s=1.9, frames=20304),
        "fast": SpeedRegime(lap_time_s=14.85, lap_time_sd_s=0.8, frames=19250),
    }


class SpeedStudyConfig(_Common):
    """`drivelab study speed`: task shift between slow and fast driving (the paper's Tables 3-5, Figure 3)."""

    kind: Literal["speed"] = "speed"
    driver: Literal["model", "expert"] = "model"  # who drives the collection: the teacher model, or the sim
    teacher_model: TeacherModelSettings = Field(default_factory=TeacherModelSettings)
    speeds: dict[Literal["slow", "fast"], SpeedRegime] = Field(default_factory=_default_speeds)
    recoveries: RecoverySettings | None = None  # teacher-only data by default, as the paper's was
    erase_before_s: Annotated[float, Field(ge=0.0, le=60.0)] = 5.0  # Donkey's default: frames before a hit
    architectures: Annotated[list[Literal["linear", "conv3d"]], Field(min_length=1, max_length=2)] = [
        "linear",
        "conv3d",
    ]
    folds: Annotated[int, Field(ge=2, le=20)] = 5
    periods: Annotated[int, Field(ge=1, le=100)] = 10  # the interleaved folds' periods along time
    crop_top: dict[Literal["linear", "conv3d"], Annotated[int, Field(ge=0, le=119)]] = {
        "linear": 0,
        "conv3d": 60,
    }  # the paper keeps 60 of 120 rows for its multi-frame model
    onpolicy_laps: Annotated[int, Field(ge=1, le=1000)] = 10  # infractions are reported per 10 laps
    ood: bool = True
    skip_control: bool = True  # slow data with every other frame skipped: the synthetic-fast control

    @field_validator("speeds")
    @classmethod
    def _both(cls, v: dict[str, SpeedRegime]) -> dict[str, SpeedRegime]:
        if set(v) != {"slow", "fast"}:
            raise ValueError("give both speeds, slow and fast")
        if v["slow"].lap_time_s <= v["fast"].lap_time_s:
            raise ValueError("the slow lap time must be longer than the fast one")
        return v


class SearchSettings(_Model):
    """The fastest-safe-lap search of every delay-study cell (drivelab.core.runs.SearchSpec, throttle)."""

    start: Annotated[float, Field(gt=0.0, le=1.0)] = 0.3
    step: Annotated[float, Field(gt=0.0, le=1.0)] = 0.05
    limit: Annotated[float, Field(gt=0.0, le=1.0)] = 1.0
    laps_per_step: Annotated[int, Field(ge=1, le=100)] = 3
    regular_hits: Annotated[int, Field(ge=1, le=100)] = 2
    final_laps: Annotated[int, Field(ge=1, le=1000)] = 25  # the paper: "around 25 laps"


class DelayStudyConfig(_Common):
    """`drivelab study delay`: label shifting against compute delay (the paper's Tables 6-7 and appendix)."""

    kind: Literal["delay"] = "delay"
    # The data: the simulator's expert regime (8.33 s laps, calibrated to the paper's 8.33 ± 0.414 s). Table
    # 6's task threshold is the collected data's own flying-lap mean + 2 sd, measured, not a config value.
    train_frames: Frames = 58275  # 46,620 training + 11,655 validation frames (a random 80/20 split)
    test_frames: Frames = 46000  # "a separate test set of approximately 46,000 frames"
    val_fraction: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.2
    shifts_ms: Annotated[list[int], Field(min_length=1, max_length=20)] = [-100, -50, 0, 50, 100, 150, 200]
    compute_ms_list: Annotated[list[Annotated[float, Field(ge=0.0, le=1000.0)]], Field(min_length=1)] = [
        24.0,
        49.0,
        74.0,
        99.0,
        124.0,
    ]  # the paper's computation times: 24 ms plus 0-100 ms of added wait
    pipelined: list[bool] = [False, True]  # one frame at a time (the paper), and pipelined (its future work)
    search: SearchSettings = Field(default_factory=SearchSettings)

    @field_validator("shifts_ms")
    @classmethod
    def _whole_records(cls, v: list[int]) -> list[int]:
        step = 1000.0 / HZ
        bad = [s for s in v if s % step]
        if bad:
            raise ValueError(f"label shifts must be multiples of {step:g} ms at {HZ:g} Hz, got {bad}")
        if len(set(v)) != len(v):
            raise ValueError("label shifts repeat")
        return sorted(v)

    @field_validator("compute_ms_list")
    @classmethod
    def _computation_times(cls, v: list[float], info: ValidationInfo) -> list[float]:
        # here, not only in study.delay.build_steps: the server validates a config with this module alone
        nominal = info.data.get("compute_ms")
        if nominal is not None and (bad := [c for c in v if c < nominal]):
            raise ValueError(
                f"{bad} is below the nominal compute time compute_ms = {nominal:g} ms (a computation time "
                "is the compute plus an artificial delay of at least 0)"
            )
        if len({f"{c:g}" for c in v}) != len(v):  # the step keys name a computation time as {:g}
            raise ValueError(f"computation times repeat (to 6 significant digits): {v}")
        return v

    @field_validator("pipelined")
    @classmethod
    def _pipelined(cls, v: list[bool]) -> list[bool]:
        if not v or len(set(v)) != len(v):
            raise ValueError("pipelined: [false], [true] or [false, true]")
        return v


StudyConfig = SpeedStudyConfig | DelayStudyConfig
KINDS = ("speed", "delay")


def parse_config(data: Any) -> StudyConfig:
    """A config from parsed JSON/TOML; StudyConfigError names each bad field."""
    if not isinstance(data, dict):
        raise StudyConfigError("a study config is an object with a 'kind' (speed or delay)")
    kind = data.get("kind")
    if kind not in KINDS:
        raise StudyConfigError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    try:
        if kind == "speed":
            return SpeedStudyConfig.model_validate(data)
        return DelayStudyConfig.model_validate(data)
    except ValidationError as exc:
        lines = [f"{'.'.join(str(p) for p in e['loc']) or 'config'}: {e['msg']}" for e in exc.errors()]
        raise StudyConfigError("invalid study config:\n  " + "\n  ".join(lines)) from None
    except ValueError as exc:  # a validator's own message (variance)
        raise StudyConfigError(f"invalid study config: {exc}") from None


def load_config(path: str | Path) -> StudyConfig:
    """A config file: .toml, or JSON for any other name; StudyConfigError when unreadable or invalid."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise StudyConfigError(f"{p}: {exc}") from None
    try:
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, ValueError) as exc:
        raise StudyConfigError(f"{p}: not valid {'TOML' if p.suffix == '.toml' else 'JSON'}: {exc}") from None
    return parse_config(data)


def quick_config(kind: str) -> StudyConfig:
    """The small config of ``--quick``: every step and table of the full study, on tiny data."""
    if kind == "speed":
        # The simulator's expert drives the collection: a teacher model good enough to drive the fast speed
        # takes more data and epochs than ten minutes allow (at 3 x 1,200 frames and 8 epochs it hit the wall
        # 25 times in 5 fast laps, and cleaning left 52 of 2,278 frames). Single-frame input 61 rows (crop 59,
        # the closest valid padding allows to the paper's 60): 2.7x faster to train than the whole frame.
        # Batches of 32: the single-frame net sits at the label mean for its first ~100-200 steps, which
        # 8 epochs of batches of 128 on ~1,000 samples never got past (val MAE = the mean's).
        return SpeedStudyConfig(
            driver="expert",
            teacher_model=TeacherModelSettings(speeds_m_s=[0.6, 0.9, 1.2], frames_per_speed=1200),
            speeds={
                "slow": SpeedRegime(lap_time_s=24.25, lap_time_sd_s=1.9, frames=1000),
                "fast": SpeedRegime(lap_time_s=14.85, lap_time_sd_s=0.8, frames=1000),
            },
            folds=5,
            periods=2,
            crop_top={"linear": 59, "conv3d": 60},
            onpolicy_laps=2,
            train=TrainSettings(max_epochs=10, patience=5, batch_size=32),
        )
    if kind == "delay":
        # measured: on 2,500 frames a model leaves the predict-the-mean plateau after some hundreds of
        # updates (batches of 16, 6 epochs; patience = epochs, so it never stops on the plateau); coarse
        # search steps, few laps
        return DelayStudyConfig(
            train_frames=2500,
            test_frames=600,
            search=SearchSettings(start=0.3, step=0.1, laps_per_step=1, final_laps=2),
            train=TrainSettings(max_epochs=6, patience=6, batch_size=16),
        )
    raise StudyConfigError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")


def default_config(kind: str) -> StudyConfig:
    """The full-size config of a kind: the paper's sizes."""
    return parse_config({"kind": kind})
