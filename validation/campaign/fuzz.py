"""Fuzzed bad input to `labkit run`: hypothesis strategies of bad procedures and station files
(wrong types, unknown steps and keys, demands beyond the envelope, missing fields, YAML syntax
errors, huge numbers, NaN), and the check that each is refused with one line naming the file,
the line and the field, without a traceback, before one byte reaches an instrument (simulators
reached by address count what reaches them)."""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from campaign.runs import PROCEDURES, cli

FAULT_PROCEDURE = PROCEDURES / "fault_static.yaml"


@dataclass
class BadInput:
    kind: str
    procedure: str                 # procedure file text
    station: str | None = None     # station file text, when the station is what is wrong
    target: str = "procedure"      # the file the message must name
    line: int | None = 1           # line the message must name (None: a file without lines)
    line_max: int | None = None    # YAML syntax errors: PyYAML may notice later, up to here
    field: str = ""                # what the message must say right after "file:line: "


def strategies():
    """Hypothesis strategies of bad procedures and station files (imported lazily)."""
    from hypothesis import strategies as st

    from labkit.procedure.schema import STEP_KINDS

    num = lambda lo, hi: st.floats(lo, hi, allow_nan=False).map(lambda v: round(v, 3))  # noqa: E731
    non_finite = st.sampled_from([".nan", ".NaN", ".inf", "-.inf", "1e400", "-1e400"])
    wrong = st.sampled_from(['"soon"', "[1, 2]", "{a: 1}", "true", "off", "'5'", "null"])
    ident = st.from_regex(r"[a-z][a-z_]{1,11}", fullmatch=True)

    @st.composite
    def base_steps(draw):
        a, b, c = (draw(num(-180, 179)) for _ in range(3))
        imu = draw(st.sampled_from(["imu: {mode: continuous}", "imu: {mode: polled, rate_hz: 20}",
                                    "imu: {mode: polled, rate_hz: 5}"]))
        steps = [draw(st.sampled_from(["servo: on", "servo: {state: on}", "servo: true"])),
                 f"position: {{outer_deg: {a}, middle_deg: {b}, inner_deg: {c}}}", imu,
                 f"warmup: {{duration_s: {draw(num(0.5, 60))}}}"]
        if draw(st.booleans()):
            steps.append(f"wait: {{duration_s: {draw(num(0.1, 30))}, reason: settle}}")
        steps += [f"record: {{duration_s: {draw(num(1, 600))}, label: static}}",
                  draw(st.sampled_from(["servo: off", "stop: all"]))]
        if steps[-1] == "stop: all":
            steps.append("servo: off")
        return steps

    def doc(steps, name="fz"):
        return "\n".join([f"name: {name}", "steps:"] + [f"  - {s}" for s in steps]) + "\n"

    def at(steps, i, step):
        return steps[:i] + [step] + steps[i:]

    # field path -> step text with the bad value in place of {v}
    numeric = {
        "wait.duration_s": "wait: {{duration_s: {v}}}",
        "warmup.duration_s": "warmup: {{duration_s: {v}}}",
        "record.duration_s": "record: {{duration_s: {v}, label: x}}",
        "position.outer_deg": "position: {{outer_deg: {v}}}",
        "position.inner_deg": "position: {{middle_deg: 0, inner_deg: {v}}}",
        "rate.rate_dps": "rate: {{axis: outer, rate_dps: {v}}}",
        "rate.accel_dps2": "rate: {{axis: outer, rate_dps: 5, accel_dps2: {v}}}",
        "imu.rate_hz": "imu: {{mode: polled, rate_hz: {v}}}",
        "check.packet_loss_max": "check: {{packet_loss_max: {v}}}",
    }
    too_big = {"wait.duration_s": 86400, "warmup.duration_s": 86400, "record.duration_s": 86400,
               "position.outer_deg": 360, "position.inner_deg": 360, "rate.rate_dps": 10000,
               "rate.accel_dps2": 100000, "imu.rate_hz": 1000, "check.packet_loss_max": 1}
    missing = {"wait.duration_s": "wait: {reason: x}", "record.duration_s": "record: {label: x}",
               "record.label": "record: {duration_s: 5}", "rate.axis": "rate: {rate_dps: 5}",
               "rate.rate_dps": "rate: {axis: outer}", "imu.mode": "imu: {rate_hz: 20}",
               "warmup.duration_s": "warmup: {}", "position": "position: {}",
               "check": "check: {}"}
    typed = {"servo": "servo: {v}", "imu.mode": "imu: {{mode: {v}}}",
             "rate.axis": "rate: {{axis: {v}, rate_dps: 5}}",
             "record.label": "record: {{duration_s: 5, label: {v}}}",
             "stop": "stop: {v}", "wait.reason": "wait: {{duration_s: 1, reason: {v}}}"}
    OPTIONAL = {"position.inner_deg", "rate.accel_dps2"}
    TEXT = {"record.label", "wait.reason"}
    limits = {"outer": 500.0, "middle": 750.0, "inner": 1000.0}
    accels = {"outer": 275.02, "middle": 366.693, "inner": 859.437}

    @st.composite
    def bad_procedure(draw):
        steps = draw(base_steps())
        kind = draw(st.sampled_from(["unknown_step", "wrong_type", "non_finite", "huge",
                                     "envelope_rate", "envelope_accel", "missing", "unknown_key",
                                     "duplicate_key", "syntax", "order", "document"]))
        i = draw(st.integers(0, len(steps)))
        if kind == "unknown_step":
            name = draw(ident.filter(lambda k: k not in STEP_KINDS))
            return BadInput(kind, doc(at(steps, i, f"{name}: {{duration_s: 3}}")), line=3 + i,
                            field=f"steps[{i}]: unknown step")
        if kind in ("non_finite", "huge", "wrong_type"):
            table = typed if kind == "wrong_type" and draw(st.booleans()) else numeric
            path = draw(st.sampled_from(sorted(table)))
            if kind == "non_finite":
                v = draw(non_finite)
            elif kind == "huge":
                v = draw(st.sampled_from(["1e30", "1e308", "123456789012345678901234567890",
                                          "-1e300", f"{too_big[path] * 1.5:g}"]))
            elif table is numeric:
                # null is a value of its own where a field may be left out (an axis a position
                # step does not move, the station's acceleration): not a wrong type there
                v = draw(wrong.filter(lambda w: w != "null" or path not in OPTIONAL))
            else:
                # a label or a reason is any text: only a list or a mapping is wrong for them
                v = draw(st.sampled_from(["[on]", "{x: 1}"] if path in TEXT else
                                         ["maybe", "42", "[on]", "{x: 1}", "'a b'", "3.5"]))
            # servo and stop also take a mapping of their own: a wrong one names its key
            fld = f"steps[{i}].{path}" + (".x: unknown key" if v == "{x: 1}" and
                                          path in ("servo", "stop") else ":")
            return BadInput(kind, doc(at(steps, i, table[path].format(v=v))), line=3 + i,
                            field=fld)
        if kind in ("envelope_rate", "envelope_accel"):
            i = draw(st.integers(2, len(steps) - 1))      # after the servo and the position
            axis = draw(st.sampled_from(sorted(limits)))
            sign = draw(st.sampled_from([1, -1]))
            if kind == "envelope_rate":
                v = sign * draw(num(limits[axis] + 0.01, 10000))
                step, f = f"rate: {{axis: {axis}, rate_dps: {v}}}", "rate_dps"
            else:
                v = draw(num(accels[axis] + 0.01, 100000))
                step, f = f"rate: {{axis: {axis}, rate_dps: {sign * 5}, accel_dps2: {v}}}", "accel_dps2"
            return BadInput(kind, doc(at(steps, i, step)), line=3 + i, field=f"steps[{i}].rate.{f}:")
        if kind == "missing":
            path = draw(st.sampled_from(sorted(missing)))
            return BadInput(kind, doc(at(steps, i, missing[path])), line=3 + i,
                            field=f"steps[{i}].{path}:")
        if kind == "unknown_key":
            key = draw(ident.filter(lambda k: k not in ("duration_s", "reason")))
            return BadInput(kind, doc(at(steps, i, f"wait: {{duration_s: 1, {key}: 2}}")),
                            line=3 + i, field=f"steps[{i}].wait.{key}: unknown key")
        if kind == "duplicate_key":
            return BadInput(kind, doc(at(steps, i, "wait: {duration_s: 1, duration_s: 2}")),
                            line=3 + i, field=f"steps[{i}].wait.duration_s: key 'duration_s' given twice")
        if kind == "syntax":
            broken = draw(st.sampled_from(["wait: {duration_s: 3", 'wait: {duration_s: "3}',
                                           "wait: duration_s: 3", "wait: {duration_s: 3}}",
                                           "wait: [duration_s: 3", "\twait: {duration_s: 3}"]))
            text = doc(at(steps, i, "PLACEHOLDER")).replace("  - PLACEHOLDER", (
                broken if broken.startswith("\t") else "  - " + broken))
            n = text.count("\n")
            return BadInput(kind, text, line=3 + i, line_max=n + 1, field="YAML syntax error")
        if kind == "order":
            which = draw(st.sampled_from(["record_before_imu", "move_servo_off", "position_turning",
                                          "ends_turning"]))
            if which == "record_before_imu":
                return BadInput(kind, doc(at(steps, 2, "record: {duration_s: 3, label: early}")),
                                line=5, field="steps[2].record:")
            if which == "move_servo_off":
                s = at(at(steps, 2, "servo: off"), 3, "position: {outer_deg: 5}")
                return BadInput(kind, doc(s), line=6, field="steps[3].position.outer_deg:")
            if which == "position_turning":
                s = at(at(steps, 2, "rate: {axis: outer, rate_dps: 5}"), 3, "position: {outer_deg: 3}")
                return BadInput(kind, doc(s), line=6, field="steps[3].position.outer_deg:")
            s = steps[:-1] + ["rate: {axis: inner, rate_dps: -7}"]
            if s[-2] == "stop: all":
                s = s[:-2] + s[-1:]
            return BadInput(kind, doc(s), line=2 + len(s), field=f"steps[{len(s) - 1}].rate:")
        which = draw(st.sampled_from(["no_name", "bad_name", "steps_scalar", "steps_empty",
                                      "top_list", "no_steps", "step_scalar"]))
        if which == "no_name":
            return BadInput(kind, doc(steps).split("\n", 1)[1], line=1, field="name: missing")
        if which == "bad_name":
            bad = draw(st.sampled_from(["'a b'", "'x/y'", "''", "42", "[a]"]))
            return BadInput(kind, doc(steps, name=bad), line=1, field="name:")
        if which == "steps_scalar":
            return BadInput(kind, "name: fz\nsteps: 5\n", line=2, field="steps:")
        if which == "steps_empty":
            return BadInput(kind, "name: fz\nsteps: []\n", line=2, field="steps:")
        if which == "no_steps":
            return BadInput(kind, "name: fz\ndescription: nothing\n", line=1, field="steps: missing")
        if which == "step_scalar":
            return BadInput(kind, doc(at(steps, i, draw(st.sampled_from(["42", "wait", "[1]"])))),
                            line=3 + i, field=f"steps[{i}]:")
        return BadInput(kind, "- servo: on\n- servo: off\n", line=1, field="expected a procedure")

    station_lines = [
        "site:", "  name: LAB", "  latitude_deg: {lat}", "  longitude_deg: {lon}", "  height_m: {h}",
        "imu:", "  baudrate: {baud}", "  timeout_s: {timeout}",
        "table:", "  axes:",
        "    outer: {{number: {n1}, max_rate_dps: {r1}, max_accel_dps2: {a1}}}",
        "    middle: {{number: {n2}, max_rate_dps: {r2}, max_accel_dps2: {a2}{lim2}}}",
        "    inner: {{number: {n3}, max_rate_dps: {r3}, max_accel_dps2: {a3}}}",
        "base: builtin",             # the ports: the simulators' (the runs give --imu, --table)
    ]
    field_line = {"site.latitude_deg": 3, "site.longitude_deg": 4, "site.height_m": 5,
                  "imu.baudrate": 7, "imu.timeout_s": 8}

    @st.composite
    def station_values(draw):
        n = draw(st.permutations([1, 2, 3]))
        lo = draw(num(-170, -1))
        return {"lat": draw(num(-90, 90)), "lon": draw(num(-180, 360)), "h": draw(num(-500, 10000)),
                "baud": draw(st.sampled_from([38400, 57600, 115200])),   # 133 Hz needs >= 38400
                "timeout": draw(num(0.1, 60)), "n1": n[0], "n2": n[1], "n3": n[2],
                "r1": draw(num(5, 500)), "r2": draw(num(5, 750)), "r3": draw(num(5, 1000)),
                "a1": draw(num(5, 275)), "a2": draw(num(5, 366)), "a3": draw(num(5, 859)),
                "lim2": draw(st.sampled_from(["", f", position_min_deg: {lo}, position_max_deg: {-lo}"]))}

    def station_doc(v):
        return "\n".join(ln.format(**v) for ln in station_lines) + "\n"

    procedure_ok = FAULT_PROCEDURE.read_text()

    @st.composite
    def bad_station(draw):
        v = draw(station_values())
        kind = draw(st.sampled_from(["range", "non_finite", "wrong_type", "axis", "unknown_key",
                                     "syntax"]))
        lines = station_doc(v).splitlines()

        def bad(line, fld):
            return BadInput(f"station_{kind}", procedure_ok, "\n".join(lines) + "\n", "station",
                            line=line, field=fld)
        if kind in ("range", "non_finite", "wrong_type"):
            f = draw(st.sampled_from(sorted(field_line)))
            if kind == "non_finite":
                if f == "imu.baudrate":
                    f = "imu.timeout_s"
                val = draw(non_finite)
            elif kind == "wrong_type":
                val = draw(wrong.filter(lambda w: w != "null" or f != "site.name"))
                if val == "null" and f in ("site.latitude_deg", "site.longitude_deg", "site.height_m",
                                           "imu.timeout_s"):
                    val = "[0]"
            else:
                val = {"site.latitude_deg": draw(st.sampled_from(["90.5", "-91", "1e30"])),
                       "site.longitude_deg": draw(st.sampled_from(["-180.5", "361", "-1e300"])),
                       "site.height_m": draw(st.sampled_from(["-501", "10001", "1e300"])),
                       "imu.baudrate": str(draw(st.integers(1, 10**9).filter(
                           lambda b: b not in (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200)))),
                       "imu.timeout_s": draw(st.sampled_from(["0", "-1", "61", "1e300"]))}[f]
            k = field_line[f]
            lines[k - 1] = lines[k - 1].split(":")[0] + f": {val}"
            return bad(k, f + ":")
        if kind == "axis":
            axis, line = draw(st.sampled_from([("outer", 11), ("middle", 12), ("inner", 13)]))
            what = draw(st.sampled_from(["number", "max_rate_dps", "max_accel_dps2", "missing",
                                         "limits_half", "limits_order", "duplicate"]))
            base = f"    {axis}: {{number: NUM, max_rate_dps: RATE, max_accel_dps2: ACC}}"
            num_, rate, acc = {"outer": ("n1", "r1", "a1"), "middle": ("n2", "r2", "a2"),
                               "inner": ("n3", "r3", "a3")}[axis]
            text = base.replace("NUM", str(v[num_])).replace("RATE", str(v[rate])).replace(
                "ACC", str(v[acc]))
            fld = f"table.axes.{axis}."
            if what == "number":
                bad_number = draw(st.sampled_from(["0", "9", "-1", "1.5", "two"]))
                text = text.replace(f"number: {v[num_]}", f"number: {bad_number}")
                fld += "number:"
            elif what in ("max_rate_dps", "max_accel_dps2"):
                val = draw(st.one_of(non_finite, wrong.filter(lambda w: w != "null"),
                                     st.sampled_from(["0", "-5", "1e30", "100001"])))
                cur = v[rate] if what == "max_rate_dps" else v[acc]
                text = text.replace(f"{what}: {cur}", f"{what}: {val}")
                fld += what + ":"
            elif what == "missing":
                text = text.replace(f", max_accel_dps2: {v[acc]}", "")
                fld += "max_accel_dps2: missing"
            elif what == "limits_half":
                text = text[:-1] + ", position_min_deg: -10}"
                fld += "position_max_deg:"
            elif what == "limits_order":
                text = text[:-1] + ", position_min_deg: 10, position_max_deg: -10}"
                fld += "position_max_deg:"
            else:                       # the axis takes the number of the one above it
                if axis == "outer":
                    axis, line, num_ = "middle", 12, "n2"
                other = "n1" if axis == "middle" else draw(st.sampled_from(["n1", "n2"]))
                k = line - 1
                lines[k] = lines[k].replace(f"number: {v[num_]}", f"number: {v[other]}", 1)
                return bad(line, f"table.axes.{axis}: axis number")
            lines[line - 1] = text
            return bad(line, fld)
        if kind == "unknown_key":
            line, key_at = draw(st.sampled_from([(2, "site"), (7, "imu"), (11, "table.axes.outer")]))
            key = draw(ident.filter(lambda k: k not in ("name", "baudrate", "number")))
            if key_at == "table.axes.outer":
                lines[line - 1] = lines[line - 1][:-1] + f", {key}: 1}}"
            else:
                lines[line - 1] = f"  {key}: 1"
                if key in ("latitude_deg", "longitude_deg", "height_m", "timeout_s", "port",
                           "bytesize", "parity", "stopbits", "native_rate_hz", "expected_serial",
                           "units", "timeout"):
                    key = key + "x"
                    lines[line - 1] = f"  {key}: 1"
            return bad(line, f"{key_at}.{key}: unknown key")
        line = draw(st.sampled_from([3, 7, 11, 12]))
        lines[line - 1] = lines[line - 1].rstrip("}") if line >= 11 else lines[line - 1] + ": :"
        r = bad(line, "YAML syntax error")
        r.line_max = len(lines) + 1
        return r

    @st.composite
    def beyond_station(draw):
        """A good station with a narrow envelope, a procedure that asks for more."""
        v = draw(station_values())
        v.update(n1=1, n2=2, n3=3)
        steps = draw(base_steps())
        steps[1] = "position: {outer_deg: 0, middle_deg: 0, inner_deg: 0}"
        what = draw(st.sampled_from(["rate", "accel", "position", "limited_rate"]))
        i = draw(st.integers(2, len(steps) - 1))
        if what == "rate":
            r = -draw(num(v["r1"] + 0.01, 10000)) if draw(st.booleans()) else draw(num(v["r1"] + 0.01, 10000))
            s, f = at(steps, i, f"rate: {{axis: outer, rate_dps: {r}}}"), f"steps[{i}].rate.rate_dps:"
        elif what == "accel":
            a = draw(num(v["a1"] + 0.01, 100000))
            s = at(steps, i, f"rate: {{axis: outer, rate_dps: {min(1.0, v['r1'])}, accel_dps2: {a}}}")
            f = f"steps[{i}].rate.accel_dps2:"
        elif what == "position":
            lo = draw(num(-170, -1))
            v["lim2"] = f", position_min_deg: {lo}, position_max_deg: {-lo}"
            p = draw(st.sampled_from([1, -1])) * draw(num(-lo + 0.01, 360))
            i = 1
            s = steps[:1] + [f"position: {{outer_deg: 0, middle_deg: {p}, inner_deg: 0}}"] + steps[2:]
            f = "steps[1].position.middle_deg:"
        else:
            lo = draw(num(-170, -1))
            v["lim2"] = f", position_min_deg: {lo}, position_max_deg: {-lo}"
            s, f = at(steps, i, "rate: {axis: middle, rate_dps: 1}"), f"steps[{i}].rate.axis:"
        return BadInput(f"beyond_station_{what}", doc(s), station_doc(v), "procedure", line=3 + i,
                        field=f)

    return {"procedure": bad_procedure(), "station": bad_station(), "beyond_station": beyond_station(),
            "any": st.one_of(bad_procedure(), bad_station(), beyond_station())}


def check_rejected(case: BadInput, bench, work: Path) -> dict:
    """Run `labkit run` on a bad input against simulators reached by address (as real
    instruments are); it must refuse with one line naming file, line and field, and tell neither
    instrument anything (a refused run may ask the table how it is, to say it was left live)."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    proc_path, st_path, out = work / "procedure.yaml", work / "station.yaml", work / "out"
    proc_path.write_text(case.procedure, encoding="utf-8")
    argv = ["run", proc_path, "--imu", bench.imu_port, "--table", bench.table_resource,
            "--out", out, "--quiet", "--no-calibrate"]
    if case.station is not None:
        st_path.write_text(case.station, encoding="utf-8")
        argv += ["--station", st_path]
    n_cmd, n_imu = len(bench.table_sim.command_log), bench.imu_sim.bytes_received
    rc, stdout, stderr, raised = cli(argv)
    told = [ln for _, ln in list(bench.table_sim.command_log)[n_cmd:] if "?" not in ln]
    sent = len(told) + (bench.imu_sim.bytes_received - n_imu)
    file = str(st_path if case.target == "station" else proc_path)
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    why = []
    if rc != 2:
        why.append(f"exit code {rc}")
    if raised or "Traceback" in stderr:
        why.append("traceback")
    if len(lines) != 1:
        why.append(f"{len(lines)} lines on stderr")
    msg = lines[0] if lines else ""
    m = re.match(rf"labkit run: error: {re.escape(file)}(?::(\d+))?: (.*)$", msg)
    if not m:
        why.append("message does not start with the file name")
    else:
        line = int(m.group(1)) if m.group(1) else None
        hi = case.line_max or case.line
        if case.line is None:
            ok_line = line is None
        else:
            ok_line = line is not None and case.line <= line <= hi
        if not ok_line:
            why.append(f"line {line}, expected {case.line}" + (f"..{hi}" if hi != case.line else ""))
        if not m.group(2).startswith(case.field):
            why.append(f"field: expected {case.field!r}")
    if sent:
        why.append(f"{sent} bytes/commands reached an instrument")
    if out.exists() and any(out.glob("*.h5")):
        why.append("a session file was created")
    return {"kind": case.kind, "rejected": not why, "why": why, "message": msg, "sent": sent}



def fuzz_campaign(n: int, bench, work: Path, seed: int = 0) -> list[dict]:
    from hypothesis import HealthCheck, Phase, given, seed as hseed, settings

    results: list[dict] = []
    strat = strategies()["any"]

    @hseed(seed)
    @settings(max_examples=n, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(strat)
    def one(case):
        r = check_rejected(case, bench, work)
        r["procedure"], r["station"] = case.procedure, case.station
        results.append(r)

    while len(results) < n:      # hypothesis may stop early on a small space; top it up
        before = len(results)
        one()
        if len(results) == before:
            break
    return results[:n]
