"""labkit sim: the simulators behind their real transports, until Ctrl-C."""
from __future__ import annotations

import time

from labkit.cli.common import add_command
from labkit.cli.values import speed


def add_sim(sub) -> None:
    s = add_command(sub, "sim", help="start the simulators (IMU, table, GPS) until Ctrl-C")
    s.add_argument("--speed", type=speed, default=1.0,
                   help="simulated clock as a multiple of real time (default 1)")
    s.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    s.add_argument("--framing", choices=["tcp", "gpib"], default="tcp",
                   help="the table simulator's reply framing (default tcp)")
    s.add_argument("--scenario", help="a drive instead of the lab: built-in scenario (short, "
                   "thesis-route) or a scenario YAML file; the car's IMU and GPS receiver, no table")
    s.set_defaults(handler=cmd_sim)


def cmd_sim(a) -> int:
    from labkit.sim.serve import SimConfig, start_in_process

    if a.scenario is not None:
        from labkit.sim.scenario import load_scenario
        load_scenario(a.scenario)            # a bad file is one clear line, before anything starts
        cfg = SimConfig(speed=a.speed, seed=a.seed, scenario=a.scenario)
    else:
        gps = {"messages": ["POS"], "period_s": 0.5, "seed": a.seed}
        cfg = SimConfig(speed=a.speed, seed=a.seed, framing=a.framing, gps=gps)
    with start_in_process(cfg) as h:
        print(f"IMU simulator (IMU400CD): {h.imu_port}")
        if h.table_resource is not None:
            print(f"table simulator (ACL3000, {a.framing} framing): {h.table_resource}")
        period = h.gps_sim.state.period_s
        print(f"GPS simulator (Ashtech Z-12, $PASHR,POS every {period:g} s): {h.gps_port}")
        if a.scenario is not None:
            d = h.truth["drive"]
            print(f"drive {d['scenario']}: {d['duration_s']:.0f} s from {d['start_utc']}, parked "
                  f"the first {d['parked_at_start_s']:.0f} s; no table")
        print(f"clock x{a.speed:g}, seed {a.seed}. Try:")
        print(f"  python -m serial.tools.miniterm {h.imu_port} 38400")
        print(f"  python -m serial.tools.miniterm {h.gps_port} 9600")
        if h.table_resource is not None:
            print(f"  pyvisa-shell -b py   then: open {h.table_resource}")
        print("Ctrl-C to stop.", flush=True)
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            print("simulators stopped")
    return 0
