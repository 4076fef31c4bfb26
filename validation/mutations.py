"""Single-line mutations of the code where a silent bug hurts, each run against the tests that
should notice it.

    python validation/mutations.py                 # every mutation, two at a time
    python validation/mutations.py --only g0_normal_gravity writer_flush_order
    python validation/mutations.py --list          # the mutations and their tests, nothing run
    python validation/mutations.py --cold          # every mutation with an empty numba cache

Each mutation replaces one line (the text must occur exactly once) in a copy of the tree made
for it in a temporary folder; the working tree is never written. The chosen tests run there in
a fresh interpreter with PYTHONPATH on the copy and a numba cache folder of its own. A mutation
is *killed* when the tests fail (an assertion, an error, or a test's time limit), *survived*
when they pass. Before any mutation the union of the chosen tests runs on an unmutated copy:
a test that fails there would kill every mutation and prove nothing, so the run stops.

numba cache: every mutation gets its own cache folder. By default it starts as a copy of the
one the unmutated baseline compiled, so only kernels whose sources changed compile again: that
is what labkit.core.jitcache promises (cache entries keyed on every source file a kernel
reads), and the Earth-model mutations below are killed by tests of the compiled values, which a
stale entry would hide. `--cold` starts every mutation from an empty folder instead (some
minutes more: every kernel compiles in every run). numba files its entries under the source's
absolute path, so the copies are made at the same two slot paths every time.

Survivors listed as equivalent carry the reason in `equivalent`; any other survivor, or a
baseline that fails, makes the exit status 1. The last line is the JSON summary.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

ROOT = pathlib.Path(__file__).resolve().parents[1]
MAX_JOBS = 2                 # the machine's two cores
RUN_TIMEOUT_S = 900          # one mutation's pytest run, whole (each test has its own limit)


@dataclass(frozen=True)
class Mutation:
    id: str
    file: str
    old: str                 # one line's text (or a part of it), found exactly once in file
    new: str
    tests: tuple[str, ...]   # pytest node ids or files
    harm: str                # what the bug would do
    equivalent: str = ""     # why a survivor is not a bug (then survival is expected)


M = Mutation
TIMING = "tests/test_imu400_timing.py::"
# the Earth model against values typed from the standard, and the compiled kernels against it
# (the test that edits a copy of the tree and recompiles is left out: it costs a minute a run)
EARTH_TESTS = ("tests/test_earth_model.py::test_gravity_on_the_ellipsoid_is_somigliana_s",
               "tests/test_earth_model.py::test_gravity_falls_with_height_as_the_wgs84_free_air_gradient",
               "tests/test_earth_model.py::test_earth_rate_is_one_turn_per_sidereal_day",
               "tests/test_earth_model.py::test_ellipsoid_constants_and_radii",
               "tests/test_earth_model.py::test_the_compiled_kernels_hold_the_earth_model_s_values",
               "tests/test_earth_model.py::test_the_compiled_mechanization_at_rest_feels_the_earth_model_s_gravity")
MUTATIONS: tuple[Mutation, ...] = (
    # --- table: safe stop, envelope, ACL builders --------------------------------------------
    M("safe_stop_no_interlock_open", "labkit/instruments/acl_commands.py",
      'return [f":Mode:Off {a}" for a in n] + [f":Int:Open {a}" for a in n] + [":Util:Lock OFF"]',
      'return [f":Mode:Off {a}" for a in n] + [":Util:Lock OFF"]',
      ("tests/test_plan.py", "tests/test_acutrol_protocol.py"),
      "the end of a run leaves the interlocks closed: the axes hold under servo"),
    M("safe_stop_skipped_at_shutdown", "labkit/procedure/engine.py",
      "            report = self.table.safe_stop(self.plan.safe_stop_acl)\n"
      "            self._log_stop(report)",
      "            report = SafeStopReport((), {}, 0)\n            self._log_stop(report)",
      ("tests/test_engine.py",),
      "a run that started the table ends without stopping it"),
    M("plan_limited_negative_unbounded", "labkit/procedure/plan.py",
      "(travel if ax.rate_dps < 0 else 0.0)", "(travel if ax.rate_dps > 0 else 0.0)",
      ("tests/test_plan.py",),
      "a limited axis turning towards its low limit is never held to it"),
    # --- the safety monitor ---------------------------------------------------------------------
    M("telemetry_link_loss_ignored", "labkit/procedure/telemetry.py",
      "if failures >= 3 and self.error is None:", "if False and self.error is None:",
      ("tests/test_safety_monitor.py::test_a_lost_table_link_ends_the_run_within_half_a_second",),
      "a table link lost mid-record goes unnoticed: the run records on, blind"),
    M("fault_waits_for_samples_in_flight", "labkit/procedure/engine.py",
      "urgent = True   # a fault: the safe stop must not wait for packets still in flight",
      "urgent = False  # a fault: the safe stop must not wait for packets still in flight",
      ("tests/test_run_exits.py",),
      "a fault during a slowly polled record waits for its next sample before the stop"),
    M("telemetry_hold_slow", "labkit/procedure/runner.py",
      "TELEMETRY_HOLD_HZ_VIRTUAL = 2.0", "TELEMETRY_HOLD_HZ_VIRTUAL = 0.2",
      ("tests/test_run_exits.py",
       "tests/test_shipped_e2e.py::test_the_session_is_the_plan_recorded"),
      "a fault during a static hold is seen 5 s late"),
    M("telemetry_wall_slow", "labkit/procedure/runner.py",
      "TELEMETRY_HZ_WALL = 12.5", "TELEMETRY_HZ_WALL = 2.5",
      ("tests/test_run_e2e.py::test_telemetry_rates_meet_the_requirement",),
      "on real instruments the table is read at 2.5 Hz: faults seen late, attitude fits thin"),
    M("monitor_rate_unchecked", "labkit/instruments/monitor.py",
      "        if not (math.isfinite(r.rate_dps) and lo <= r.rate_dps <= hi):",
      "        if not math.isfinite(r.rate_dps):",
      ("tests/test_plan.py::test_the_monitor_flags_a_held_rate_that_is_not_the_plans",
       "tests/test_safety_monitor.py::test_another_clients_rate_demand_ends_the_run_and_the_table_is_safe_within_2_s"),
      "another client's gentle ramp to another rate goes on for the rest of the record"),
    M("guardian_heartbeat_ignored", "labkit/instruments/guardian.py",
      "if last is not None and now - last >= self._timeout_s() - 1e-6 and self.wire.settled() \\",
      "if False and now - last >= self._timeout_s() - 1e-6 and self.wire.settled() \\",
      ("tests/test_safety_monitor.py::test_a_frozen_run_is_stopped_by_its_guardian_and_ends_saying_so",),
      "a frozen run's table turns on until the run wakes"),
    M("step_limit_not_read_back", "labkit/procedure/engine.py",
      "            if held.mismatches:\n"
      "                raise TableError(f\"{self.table.resource}: the controller does not hold the \"",
      "            if False:\n"
      "                raise TableError(f\"{self.table.resource}: the controller does not hold the \"",
      ("tests/test_safety_monitor.py::test_a_controller_that_ignores_a_steps_limit_never_ramps_on_its_own",),
      "a ramp at the factory acceleration when the controller ignored the step's limit"),
    M("reconnect_not_verified", "labkit/instruments/acutrol.py",
      "        if self.verify is not None:\n            self._verifying = True",
      "        if False:\n            self._verifying = True",
      ("tests/test_safety_monitor.py::test_a_controller_restart_stops_the_run_before_any_motion_on_factory_limits",),
      "a restarted controller turns the table on its factory limits"),
    M("lock_by_text", "labkit/instruments/locks.py",
      "        address = canonical_address(address)", "        address = address",
      ("tests/test_run_guardian.py::test_a_second_run_through_another_name_of_the_table_is_refused_and_sends_nothing",),
      "a second run through another name of the table takes it over"),
    M("safe_stop_confirmed_unread", "labkit/instruments/protocols.py",
      "return set(self.states) == set(AXES) and all(s.safe for s in self.states.values())",
      "return all(s.safe for s in self.states.values())",
      ("tests/test_acutrol_protocol.py",),
      "a stop with no read-back (a dead link) is reported as confirmed safe"),
    M("safe_stop_first_line_only", "labkit/instruments/acutrol.py",
      "                for line in lines:\n                    for attempt in (1, 2):",
      "                for line in lines[:1]:\n                    for attempt in (1, 2):",
      ("tests/test_acutrol_protocol.py",),
      "only the first axis is switched off"),
    M("envelope_negative_rate", "labkit/core/axes.py",
      "        if abs(r) > c.max_rate_dps:", "        if r > c.max_rate_dps:",
      ("tests/test_plan.py",),
      "a rate demand of -1000 deg/s passes the envelope check"),
    M("envelope_position_limit", "labkit/core/axes.py",
      "if c.position_max_deg is not None and p > c.position_max_deg:",
      "if c.position_max_deg is not None and p > c.position_max_deg + 360.0:",
      ("tests/test_plan.py",),
      "a limited axis is sent past its stop"),
    M("envelope_accel", "labkit/core/axes.py",
      "        if abs(a) > c.max_accel_dps2:", "        if abs(a) > 2.0 * c.max_accel_dps2:",
      ("tests/test_plan.py", "tests/test_station.py"),
      "twice the station's acceleration is accepted"),
    M("acl_rate_mode_before_demand", "labkit/instruments/acl_commands.py",
      'return [f":Dem:Rate {axis_number},{num(rate_dps)};:Mode:Rate {axis_number}"]',
      'return [f":Mode:Rate {axis_number};:Dem:Rate {axis_number},{num(rate_dps)}"]',
      ("tests/test_acutrol_protocol.py", "tests/test_plan.py"),
      "rate mode entered before the new demand: the axis runs at the previous one first"),
    M("acl_number_precision", "labkit/instruments/acl_commands.py",
      's = f"{float(x):.6f}".rstrip("0").rstrip(".")',
      's = f"{float(x):.2f}".rstrip("0").rstrip(".")',
      ("tests/test_acutrol_protocol.py", "tests/test_plan.py", "tests/test_acl_limits.py"),
      "positions rounded to 0.01 deg (36 arcsec)"),
    M("acl_servo_on_opens", "labkit/instruments/acl_commands.py",
      'return [_chain(":Mode:Off", n), _chain(":Int:Close" if on else ":Int:Open", n)]',
      'return [_chain(":Mode:Off", n), _chain(":Int:Close" if not on else ":Int:Open", n)]',
      ("tests/test_acutrol_protocol.py", "tests/test_plan.py"),
      "servo on and off swapped"),
    # --- IMU: framing, decoding, counter ------------------------------------------------------
    M("frame_checksum_short", "labkit/instruments/imu400_frame.py",
      "    for k in range(p + 1, p + 17):", "    for k in range(p + 1, p + 16):",
      ("tests/test_imu400_codec.py", "tests/test_imu400_protocol.py"),
      "the checksum leaves out the counter's low byte: good packets rejected, or bad accepted"),
    M("frame_word_byte_order", "labkit/instruments/imu400_frame.py",
      "words[m, j] = (np.uint16(buf[i + 1 + 2 * j]) << 8) | np.uint16(buf[i + 2 + 2 * j])",
      "words[m, j] = (np.uint16(buf[i + 2 + 2 * j]) << 8) | np.uint16(buf[i + 1 + 2 * j])",
      ("tests/test_imu400_codec.py", "tests/test_imu400_protocol.py"),
      "little-endian words: every value garbage"),
    M("walk_checksum_short", "labkit/instruments/imu400_walk.py",
      "    return 1 if (sum(buf[p + 1:p + PACKET_LEN - 1]) & 0xFF)",
      "    return 1 if (sum(buf[p + 1:p + PACKET_LEN - 2]) & 0xFF)",
      ("tests/test_imu400_codec.py", "tests/test_imu400_protocol.py"),
      "a live read's checksum leaves out the counter's low byte: good packets rejected"),
    M("walk_word_byte_order", "labkit/instruments/imu400_walk.py",
      "    words = (arr[at].astype(np.uint16) << 8) | arr[at + 1]",
      "    words = (arr[at + 1].astype(np.uint16) << 8) | arr[at]",
      ("tests/test_imu400_codec.py", "tests/test_imu400_protocol.py"),
      "a live read's words little-endian: every value garbage"),
    M("walk_rival_ignored", "labkit/instruments/imu400_walk.py",
      "        k = buf.find(_HEADER_BYTE, i + 1, i + PACKET_LEN)\n        while k >= 0:",
      "        k = -1\n        while k >= 0:",
      ("tests/test_imu400_codec.py",),
      "a live read takes the first valid window, never its better-linked rival"),
    M("decode_unsigned_rates", "labkit/instruments/imu400_codec.py",
      "        rate_dps=signed[:, 0:3] * unit.rate_dps_per_count,",
      "        rate_dps=w[:, 0:3] * unit.rate_dps_per_count,",
      ("tests/test_imu400_codec.py", "tests/test_imu400_protocol.py"),
      "a negative rate reads as a large positive one"),
    # --- the unit's counter: unwrapped from evidence -----------------------------------------
    M("unwrap_first_step_only", "labkit/instruments/imu400_clock.py",
      "        base = s1 + inner_ticks",
      "        base = s1",
      (TIMING + "test_no_wrap_is_invented_and_times_hold_to_a_millisecond",
       TIMING + "test_a_long_silence_is_counted_from_the_receive_times"),
      "the wraps between two reads from the first counter step alone: a read holding several "
      "samples arriving late adds a whole wrap (the counter runs ahead, records take in the "
      "next motion)"),
    M("unwrap_ignores_the_byte_count", "labkit/instruments/imu400_clock.py",
      "        return np.maximum(1, np.rint(gaps / PACKET_LEN).astype(np.int64))",
      "        return np.ones(raw.size, np.int64)",
      (TIMING + "test_packets_lost_to_bad_checksums_leave_their_bytes_and_no_wrap_is_missed",),
      "packets lost to bad checksums taken as none: a fast counter loses a wrap per two lost"),
    # --- the unit's clock: fit and application ------------------------------------------------
    M("clock_fit_not_robust", "labkit/instruments/imu400_codec.py",
      "                w = np.where(u < 1.0, (1.0 - u ** 2) ** 2, 0.0)",
      "                w = np.ones_like(u)",
      ("tests/test_imu400_codec.py",),
      "late reads pull the clock model: sample times biased by the host's latency"),
    M("clock_model_not_applied", "labkit/session/store.py",
      '    if clock_model.get("applied_to_t_s") and len(t):',
      '    if clock_model.get("applied_to_t_s") and len(t) and False:',
      ("tests/test_session_writer.py", "tests/test_session_import.py", "tests/test_long_records.py"),
      "imu/t_s stays the host receive time: read latency in every sample time"),
    M("clock_model_not_applied_streamed", "labkit/session/store.py",
      '        if self.time_basis == "counter clock model":',
      '        if self.time_basis == "counter clock model" and False:',
      ("tests/test_long_records.py", "tests/test_session_writer.py"),
      "a long record streamed in blocks times its samples by the receive time"),
    M("clock_model_never_trusted", "labkit/instruments/imu400_clock.py",
      "                       not reason, reason)",
      "                       False, reason)",
      ("tests/test_engine.py", "tests/test_imu400_e2e.py",
       TIMING + "test_an_hour_of_a_counter_wrapping_every_three_samples_read_in_bursts"),
      "a run never applies its fitted clock model to the sample times"),
    M("clock_fit_through_the_latency", "labkit/instruments/imu400_clock.py",
      "lower_hull_line(x[keep], t[keep]) if keep.sum() >= 2",
      "(robust.offset_s, robust.tick_s) if True",
      (TIMING + "test_no_wrap_is_invented_and_times_hold_to_a_millisecond",),
      "the clock fitted through the receive times, not under them: every sample time late by "
      "the typical read latency, and its tick off by the latency's drift"),
    M("clock_refusal_off", "labkit/instruments/imu400_clock.py",
      "    elif worst > latency_max_s:",
      "    elif False:",
      (TIMING + "test_a_miscounted_counter_is_refused_and_says_why",
       TIMING + "test_a_restarted_unit_refuses_the_clock"),
      "a clock model no read latency can explain (a miscounted wrap) applied to the samples"),
    # --- calibration data checks --------------------------------------------------------------
    M("record_checks_never_refuse", "labkit/calib/checks.py",
      '    chk.verdict = "refused" if refused else "warning" if warned else "ok"',
      '    chk.verdict = "warning" if refused or warned else "ok"',
      ("tests/test_calib_checks.py",),
      "a record holding the next motion, or far noisier than the unit, used in the estimates"),
    M("record_ends_not_tested", "labkit/calib/checks.py",
      "    if z[j, c] > REFUSE_Z:",
      "    if z[j, c] > 1e9 * REFUSE_Z:",
      ("tests/test_calib_checks.py",),
      "a record whose end holds the next motion is not refused for it"),
    M("import_continuous_at_any_rate", "labkit/session/importer.py",
      "    if mode == \"continuous\" and abs(rate_hz / native - 1.0) > CONTINUOUS_RATE_TOLERANCE:",
      "    if False:",
      ("tests/test_session_import.py",),
      "a polled capture imported as continuous at 20 Hz: sigmas 0.39x too small"),
    M("result_never_renamed", "labkit/session/rewrite.py",
      "            os.replace(tmp, path)",
      "            pass",
      ("tests/test_session_store.py",),
      "a stored result stays in the hidden copy: the calibration is not found again"),
    # --- session: writer, repair -------------------------------------------------------------
    M("writer_flush_order", "labkit/session/writer.py",
      "            for c in self._cols.values():      # raw bytes before their index",
      "            for c in reversed(list(self._cols.values())):      # raw bytes before their index",
      ("tests/test_session_writer.py",),
      "a kill between two datasets leaves an index pointing past the bytes"),
    M("writer_flush_hangs", "labkit/session/writer.py",
      "            self._f.flush()\n        except (OSError, RuntimeError) as e:",
      "            threading.Event().wait()\n        except (OSError, RuntimeError) as e:",
      ("tests/test_session_writer.py",),
      "a flush that never returns (a hung disk): the suite must fail on the test's time limit"),
    M("writer_end_status_lost", "labkit/session/writer.py",
      '            self._dirty[L.STATUS] = np.array(status.encode(), dtype=f"S{L.STATUS_LEN}")',
      '            self._dirty[L.STATUS] = np.array(b"completed", dtype=f"S{L.STATUS_LEN}")',
      ("tests/test_session_writer.py",),
      "a failed or aborted run is stored as completed"),
    M("writer_end_without_flush", "labkit/session/writer.py",
      "                try:\n                    self._flush_locked()\n                except SessionError:\n"
      "                    self._flush_end_only()",
      "                try:\n                    pass\n                except SessionError:\n"
      "                    self._flush_end_only()",
      ("tests/test_session_writer.py",),
      "close() drops everything appended since the last periodic flush, and the end record"),
    M("repair_live_writer", "labkit/session/repair.py",
      "    if s.status == L.RUNNING:", "    if s.status == L.RUNNING and False:",
      ("tests/test_session_store.py",),
      "repair clears the flags of a file a live writer holds"),
    # --- calibration filter: predict and update -----------------------------------------------
    M("filter_innovation_sign", "labkit/nav/kernels.py",
      "        d = z[i] - x[i]", "        d = x[i] - z[i]",
      ("tests/test_calib_filter.py", "tests/test_report_fixtures.py"),
      "the update pushes the state away from the measurement"),
    M("filter_innovation_sign_fixtures", "labkit/nav/kernels.py",
      "        d = z[i] - x[i]", "        d = x[i] - z[i]",
      ("tests/test_report_fixtures.py",),
      "the same, seen by the fixture report alone (every record calibrated afresh)"),
    M("filter_no_process_noise", "labkit/nav/kernels.py",
      "            P[i, j] = 0.5 * (P16[i, j] + P16[j, i]) + Q[i, j]",
      "            P[i, j] = 0.5 * (P16[i, j] + P16[j, i])",
      ("tests/test_calib_filter.py", "tests/test_calib_nees.py"),
      "no process noise: the covariance collapses and the filter stops listening"),
    M("filter_gyro_noise_dt2", "labkit/nav/kernels.py",
      "            out[6 + i, 6 + j] = q_gyro * dt_s * s",
      "            out[6 + i, 6 + j] = q_gyro * dt_s * dt_s * s",
      ("tests/test_calib_filter.py", "tests/test_calib_nees.py"),
      "attitude process noise scaled by dt twice: too small by the sample rate"),
    M("filter_gain_transpose", "labkit/nav/kernels.py",
      "            x[i] += KT[k, i] * yk", "            x[i] += KT[k, i] * y[i % 9]",
      ("tests/test_calib_filter.py",),
      "the state is corrected with the wrong innovation component"),
    # --- procedure check gates --------------------------------------------------------------
    M("check_always_ok", "labkit/procedure/checks.py",
      "    ok = all(r[0] for r in results)", "    ok = True",
      ("tests/test_engine.py",),
      "a procedure's `check` never fails"),
    M("check_packet_loss_ok", "labkit/procedure/checks.py",
      "    return loss <= limit, (f\"packet loss", "    return True, (f\"packet loss",
      ("tests/test_engine.py",),
      "a record that lost packets passes its packet-loss check"),
    M("check_timing_ok", "labkit/procedure/checks.py",
      "    return q.faults <= limit, (", "    return True, (",
      ("tests/test_engine.py",),
      "timing faults never fail the check"),
    M("check_temperature_ok", "labkit/procedure/checks.py",
      "    ok = (lo is None or t >= lo) and (hi is None or t <= hi)",
      "    ok = (lo is None or t >= lo) or (hi is None or t <= hi)",
      ("tests/test_engine.py",),
      "a temperature band with both ends checks only one"),
    # --- report verdicts ---------------------------------------------------------------------
    M("verdict_guard_band_inverted", "labkit/report/verdicts.py",
      "    if v + COVERAGE * u <= limit:", "    if v - COVERAGE * u <= limit:",
      ("tests/test_report_stats.py",),
      "a deviation within its uncertainty of the limit passes instead of inconclusive"),
    M("verdict_never_fails", "labkit/report/verdicts.py",
      '    return "fail" if v - COVERAGE * u > limit else "inconclusive"',
      '    return "inconclusive"',
      ("tests/test_report_stats.py",),
      "a unit outside its limits is never failed"),
    M("verdict_outlier_k_doubled", "labkit/report/verdicts.py",
      "        if z[j] <= k:",
      "        if z[j] <= 2.0 * k:",
      ("tests/test_report_stats.py",),
      "a mounting 3 to 6 sigma from the others is not flagged as an outlier"),
    M("verdict_percentage_on_zero_mean", "labkit/report/verdicts.py",
      "    meaningful = abs(mean) >= MEANINGFUL_MEAN * spread",
      "    meaningful = True",
      ("tests/test_report_stats.py", "tests/test_report_fixtures.py"),
      "a near-zero mean's percentage deviation decides the verdict"),
    # --- Earth model -------------------------------------------------------------------------
    M("g0_normal_gravity", "labkit/core/earth.py",
      "G0_MPS2 = 9.780327", "G0_MPS2 = 9.80665",
      EARTH_TESTS,
      "standard gravity for normal gravity at the equator: a 2.7 mg bias on the z accelerometer"),
    M("g0_reaches_the_compiled_kernels", "labkit/core/earth.py",
      "G0_MPS2 = 9.780327", "G0_MPS2 = 9.80665",
      ("tests/test_earth_model.py::test_the_compiled_kernels_hold_the_earth_model_s_values",
       "tests/test_earth_model.py::test_the_compiled_mechanization_at_rest_feels_the_earth_model_s_gravity"),
      "the same edit, seen only by the tests that compare the compiled kernels with the Python model",
      equivalent="must survive: the kernels' cache entries (copied from the baseline) are keyed "
                 "on earth.py, so the kernels compile afresh with the edited constant and agree "
                 "with the Python model; a stale entry would fail these tests"),
    M("gravity_latitude_term", "labkit/core/earth.py",
      "g_lat = G0_MPS2 * (1.0 + 0.0053024 * s2 - 0.0000058 * 4.0 * s2 * (1.0 - s2))",
      "g_lat = G0_MPS2 * (1.0 + 0.0053024 * (1.0 - s2) - 0.0000058 * 4.0 * s2 * (1.0 - s2))",
      EARTH_TESTS,
      "gravity's latitude dependence mirrored (cos^2 for sin^2)"),
    M("gravity_free_air", "labkit/core/earth.py",
      "return g_lat - (3.0877e-6 - 0.0044e-6 * s2) * h_m + 0.072e-12 * h_m * h_m",
      "return g_lat + (3.0877e-6 - 0.0044e-6 * s2) * h_m + 0.072e-12 * h_m * h_m",
      EARTH_TESTS,
      "gravity grows with height (0.4 mg at the lab's 641 m)"),
    M("earth_rate", "labkit/core/earth.py",
      "OMEGA_IE_RPS = 7.2921115e-5", "OMEGA_IE_RPS = 7.2921115e-6",
      EARTH_TESTS,
      "a tenth of the Earth rate: a 13 deg/h error in every gyro reference"),
    M("earth_radius", "labkit/core/earth.py",
      "    return A_M * (1.0 - E2) / (w2 * sw), A_M / sw",
      "    return A_M * (1.0 - E2) / (w2 * sw), A_M * sw",
      EARTH_TESTS,
      "the prime-vertical radius wrong: east velocity mapped into longitude wrongly"),
    # --- field navigator: the GPS weighting and the bias process -------------------------------
    M("nav_white_not_dop_scaled", "labkit/nav/gps_input.py",
      "white = np.broadcast_to(options.gps_white_m * dop, dop.shape)",
      "white = np.broadcast_to(options.gps_white_m * 1, dop.shape)",
      ("tests/test_nav_consistency.py",),
      "every fix's white noise as if its DOP were 1: fixes in bad geometry over-trusted"),
    M("nav_hdop_one", "labkit/nav/gps_input.py",
      "hd = np.where(fix, hdop, 1.0)", "hd = np.where(fix, 1.0, 1.0)",
      ("tests/test_nav_consistency.py",),
      "HDOP read as 1 everywhere: the weighting of fixes ignores the geometry"),
    M("nav_gyro_bias_walk_doubled", "labkit/nav/kernels.py",
      "            out[12 + i, 12 + i] = q_gyro_bias * dt_s",
      "            out[12 + i, 12 + i] = 2.0 * q_gyro_bias * dt_s",
      ("tests/test_nav_consistency.py",),
      "twice the gyro drift's random walk: a pessimistic filter whose heading sigma misleads"),
    M("nav_no_lateral_constraint", "labkit/nav/loose.py",
      "        if not self.nonholonomic or t.size < 2:",
      "        if True or t.size < 2:",
      ("tests/test_nav_consistency.py",),
      "the lateral-velocity constraint dropped: the heading drifts in straight driving"),
    # --- virtual time --------------------------------------------------------------------------
    M("lockstep_ignores_unread_commands", "labkit/sim/lockstep.py",
      "            if h_tx != s_rx:", "            if False and h_tx != s_rx:",
      ("tests/test_lockstep_clock.py",),
      "time moves on before a simulator has read the command sent to it"),
    M("lockstep_ignores_unread_replies", "labkit/sim/lockstep.py",
      "            if not closed and (h_rx != s_tx or pending):",
      "            if not closed and pending:",
      ("tests/test_lockstep_clock.py",),
      "time moves on while the host has bytes still to read: data depend on machine load"),
)


# --------------------------------------------------------------------------------- running
def tree_files() -> list[str]:
    """The working tree's files as git sees them (tracked and new, ignored ones left out)."""
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                         capture_output=True, check=True).stdout
    return [p for p in out.decode().split("\0") if p]


def copy_tree(files: list[str], dest: pathlib.Path) -> None:
    for rel in files:
        src, dst = ROOT / rel, dest / rel
        if not src.exists() and not src.is_symlink():
            continue                          # deleted in the working tree
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            os.symlink(os.readlink(src), dst)
        else:
            shutil.copy2(src, dst)            # keep mtimes: numba's index checks them


def apply(tree: pathlib.Path, m: Mutation) -> None:
    path = tree / m.file
    text = path.read_text()
    n = text.count(m.old)
    if n != 1:
        raise SystemExit(f"{m.id}: {m.file} holds the mutated text {n} times, expected once: "
                         f"{m.old!r}")
    path.write_text(text.replace(m.old, m.new))


def line_of(m: Mutation) -> int:
    text = (ROOT / m.file).read_text()
    return text[:text.find(m.old)].count("\n") + 1 if m.old in text else 0


@dataclass
class Outcome:
    verdict: str           # killed / survived / error
    seconds: float
    by: str                # the first failing test, or the pytest error
    returncode: int


def run_pytest(tree: pathlib.Path, cache: pathlib.Path, tests, extra=()) -> Outcome:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    env.update(PYTHONPATH=str(tree), NUMBA_CACHE_DIR=str(cache), PYTHONDONTWRITEBYTECODE="1",
               COLUMNS="200")
    # one process per mutation (-n 0: they already run two at a time), stopping at the first kill
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-n", "0", "-p", "no:cacheprovider",
           "-rfE", *extra, *tests]
    t0 = time.monotonic()
    try:
        done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True,
                              timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return Outcome("killed", time.monotonic() - t0, f"whole run over {RUN_TIMEOUT_S} s", -1)
    dt = time.monotonic() - t0
    out = done.stdout + done.stderr
    failed = re.findall(r"^(?:FAILED|ERROR) (.+?)(?: - (.*))?$", out, re.M)
    if done.returncode == 0:
        return Outcome("survived", dt, "", 0)
    if done.returncode in (1, 3) and (failed or "INTERNALERROR" in out):
        if not failed:                 # the session's own set-up (the kernel warm-up) failed
            line = next(ln for ln in out.splitlines() if "INTERNALERROR" in ln and "Error" in ln)
            return Outcome("killed", dt, "before the tests: " + line.split("> ", 1)[-1][:90], 3)
        node, why = failed[0]
        why = (why or "").strip()
        return Outcome("killed", dt, node + (f" ({why[:70]})" if why else ""), 1)
    tail = " | ".join(out.strip().splitlines()[-3:])
    return Outcome("error", dt, f"pytest exit {done.returncode}: {tail[:200]}", done.returncode)


class Slots:
    """MAX_JOBS fixed paths to build trees at (numba keys its cache on the source path)."""

    def __init__(self, base: pathlib.Path, n: int):
        self.free = [base / f"slot{i}" for i in range(n)]
        self.lock = threading.Lock()

    def take(self) -> pathlib.Path:
        with self.lock:
            return self.free.pop()

    def give(self, p: pathlib.Path) -> None:
        with self.lock:
            self.free.append(p)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="+", metavar="ID", help="run these mutations only")
    p.add_argument("--list", action="store_true", help="list the mutations and exit")
    p.add_argument("--cold", action="store_true", help="an empty numba cache for every mutation")
    p.add_argument("--jobs", type=int, default=MAX_JOBS, help=f"parallel runs (at most {MAX_JOBS})")
    p.add_argument("--json", help="also write the results to this file")
    a = p.parse_args(argv)
    chosen = [m for m in MUTATIONS if not a.only or m.id in a.only]
    unknown = set(a.only or ()) - {m.id for m in MUTATIONS}
    if unknown:
        p.error(f"no such mutation: {', '.join(sorted(unknown))}")
    if a.list:
        for m in chosen:
            print(f"{m.id:34s} {m.file}:{line_of(m)}  {' '.join(m.tests)}")
        return 0
    jobs = max(1, min(a.jobs, MAX_JOBS, len(chosen)))
    files = tree_files()
    for m in chosen:                           # every mutation applies before anything runs
        text = (ROOT / m.file).read_text()
        if text.count(m.old) != 1:
            raise SystemExit(f"{m.id}: {m.file} holds the mutated text {text.count(m.old)} "
                             f"times, expected once: {m.old!r}")
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="labkit-mutations-") as tmp:
        tmp = pathlib.Path(tmp)
        slots = Slots(tmp, jobs)
        caches = {}
        union = sorted({t for m in chosen for t in m.tests})

        def baseline(k_slot):
            k, slot = k_slot                   # each slot runs its share, compiling its cache
            tree, cache = slot / "tree", slot.parent / f"{slot.name}-numba"
            copy_tree(files, tree)
            cache.mkdir()                      # stays empty if these tests compile nothing
            out = run_pytest(tree, cache, union[k::jobs] or union)   # never no file: all of tests/
            caches[slot] = cache
            shutil.rmtree(tree)
            return out

        print(f"baseline: {len(union)} test files on the unmutated tree, "
              f"{jobs} slot(s) ...", flush=True)
        with ThreadPoolExecutor(jobs) as ex:
            base = list(ex.map(baseline, enumerate(list(slots.free))))
        for out in base:
            if out.verdict != "survived":
                print(f"baseline FAILED ({out.seconds:.0f} s): {out.by}")
                print(json.dumps({"baseline": "failed", "by": out.by}))
                return 1
        print(f"baseline passed ({max(o.seconds for o in base):.0f} s)\n", flush=True)
        print(f"{'mutation':34s} {'where':42s} {'result':9s} {'s':>5s}  killed by", flush=True)
        results = {}
        print_lock = threading.Lock()

        def one(m: Mutation):
            slot = slots.take()
            try:
                tree, cache = slot / "tree", slot.parent / f"{slot.name}-mut-numba"
                copy_tree(files, tree)
                apply(tree, m)
                if a.cold:
                    cache.mkdir()
                else:
                    shutil.copytree(caches[slot], cache)
                try:
                    out = run_pytest(tree, cache, m.tests)
                finally:
                    shutil.rmtree(tree, ignore_errors=True)
                    shutil.rmtree(cache, ignore_errors=True)
            finally:
                slots.give(slot)
            verdict = out.verdict
            if verdict == "survived" and m.equivalent:
                verdict = "equivalent"
            results[m.id] = (m, out, verdict)
            where = f"{m.file}:{line_of(m)}"
            with print_lock:
                print(f"{m.id:34s} {where:42s} {verdict:9s} {out.seconds:5.0f}  "
                      f"{out.by or m.equivalent}", flush=True)

        with ThreadPoolExecutor(jobs) as ex:
            list(ex.map(one, chosen))
    rows = [results[m.id] for m in chosen]
    counts = {v: sum(1 for _, _, x in rows if x == v)
              for v in ("killed", "survived", "equivalent", "error")}
    print(f"\n{len(rows)} mutations: {counts['killed']} killed, {counts['survived']} survived, "
          f"{counts['equivalent']} equivalent, {counts['error']} errors "
          f"({time.monotonic() - t_start:.0f} s, {jobs} at a time, "
          f"{'cold' if a.cold else 'baseline-seeded'} numba caches)")
    for m, out, v in rows:
        if v == "survived":
            print(f"SURVIVED {m.id}: {m.harm}")
        elif v == "error":
            print(f"ERROR {m.id}: {out.by}")
    doc = {"mutations": len(rows), **counts, "cold_cache": a.cold,
           "results": {m.id: {"file": m.file, "line": line_of(m), "result": v,
                              "seconds": round(out.seconds, 1), "by": out.by}
                       for m, out, v in rows}}
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps({k: doc[k] for k in ("mutations", "killed", "survived", "equivalent",
                                           "error", "cold_cache")}))
    return 0 if counts["survived"] == 0 and counts["error"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
