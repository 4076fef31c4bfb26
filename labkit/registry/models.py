"""Registry tables. A calibration row is written once and never changed; superseding it adds a
row to `supersession`. Times are UTC."""
from __future__ import annotations

from datetime import datetime

from sqlalchemy import (BigInteger, Boolean, CheckConstraint, DateTime, Double, ForeignKey,
                        Integer, String, Text, UniqueConstraint)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


class Base(DeclarativeBase):
    pass


class Calibration(Base):
    """One calibration result of one session, with what it was made from."""

    __tablename__ = "calibration"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    recorded_utc: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    unit_serial: Mapped[int | None] = mapped_column(BigInteger, index=True)
    unit_model: Mapped[str | None] = mapped_column(String(64))
    mounting_id: Mapped[str] = mapped_column(String(64))
    operator: Mapped[str | None] = mapped_column(String(128))
    procedure_name: Mapped[str | None] = mapped_column(String(128))
    procedure_sha256: Mapped[str] = mapped_column(String(64))
    session_path: Mapped[str] = mapped_column(Text)
    session_sha256: Mapped[str] = mapped_column(String(64))
    session_run_id: Mapped[str] = mapped_column(String(255), index=True)
    session_start_utc: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), index=True)
    session_status: Mapped[str] = mapped_column(String(32))
    session_labkit_version: Mapped[str | None] = mapped_column(String(32))
    software_version: Mapped[str] = mapped_column(String(32))     # labkit that recorded it
    test_type: Mapped[str] = mapped_column(String(64))
    nominal_rate_hz: Mapped[float | None] = mapped_column(Double)
    simulated: Mapped[bool] = mapped_column(Boolean)
    # JSON {instrument: identity text, or "run"}: what marked it simulated (labkit.core.simulated);
    # NULL on rows registered before labkit kept it.
    simulated_by: Mapped[str | None] = mapped_column(Text)
    n_states: Mapped[int | None] = mapped_column(Integer)
    n_samples: Mapped[int | None] = mapped_column(Integer)
    duration_s: Mapped[float | None] = mapped_column(Double)
    convergence_time_s: Mapped[float | None] = mapped_column(Double)
    filter_config_json: Mapped[str] = mapped_column(Text)
    result_json: Mapped[str] = mapped_column(Text)      # the result as `labkit calibrate --json`
    result_sha256: Mapped[str] = mapped_column(String(64))

    estimates: Mapped[list["Estimate"]] = relationship(
        back_populates="calibration", order_by="Estimate.id", lazy="selectin")


class Estimate(Base):
    """One named estimate of a result (accel_bias_x, gyro_drift_z, ...) with its 1-sigma."""

    __tablename__ = "estimate"
    __table_args__ = (UniqueConstraint("calibration_id", "name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    calibration_id: Mapped[int] = mapped_column(ForeignKey("calibration.id"), index=True)
    name: Mapped[str] = mapped_column(String(96))
    quantity: Mapped[str] = mapped_column(String(64))
    axis: Mapped[str | None] = mapped_column(String(16))
    value: Mapped[float | None] = mapped_column(Double)
    sigma: Mapped[float | None] = mapped_column(Double)
    unit: Mapped[str] = mapped_column(String(32))

    calibration: Mapped[Calibration] = relationship(back_populates="estimates")


class Supersession(Base):
    """`superseded_id` is replaced by `superseding_id`, for a reason. A result is superseded once."""

    __tablename__ = "supersession"
    __table_args__ = (CheckConstraint("superseded_id <> superseding_id", name="not_itself"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    superseded_id: Mapped[int] = mapped_column(ForeignKey("calibration.id"), unique=True)
    superseding_id: Mapped[int] = mapped_column(ForeignKey("calibration.id"), index=True)
    reason: Mapped[str] = mapped_column(Text)
    recorded_utc: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    operator: Mapped[str | None] = mapped_column(String(128))


class Report(Base):
    """A report folder that was built, and when."""

    __tablename__ = "report"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    built_utc: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    out_dir: Mapped[str] = mapped_column(Text)
    index_path: Mapped[str] = mapped_column(Text)
    kind: Mapped[str] = mapped_column(String(32))          # "repeatability" | "history"
    software_version: Mapped[str] = mapped_column(String(32))

    inputs: Mapped[list["ReportInput"]] = relationship(order_by="ReportInput.id", lazy="selectin")


class ReportInput(Base):
    """A session a report was built from, and the calibration it showed (if recorded)."""

    __tablename__ = "report_input"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    report_id: Mapped[int] = mapped_column(ForeignKey("report.id"), index=True)
    session_path: Mapped[str] = mapped_column(Text)
    session_sha256: Mapped[str | None] = mapped_column(String(64))
    calibration_id: Mapped[int | None] = mapped_column(ForeignKey("calibration.id"), index=True)
