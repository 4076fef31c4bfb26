# labkit built-in station: LABSIM (INPE), Crossbow IMU400CD on a Contraves 53M-2B / ACL3000.
# Both instruments are simulated ('sim'). Copy this file, change what differs in your lab and
# pass it with --station. A lab's file states its site, imu.port, table.resource and the three
# table.axes; one that says `base: builtin` takes what it leaves out from this file instead
# (`labkit station check` lists each value so taken). Units are in every name: _deg, _m, _s,
# _dps (deg/s), _dps2 (deg/s^2).

site:
  name: LABSIM
  latitude_deg: -23.21132308      # WGS-84, table centre (23.21 deg S)
  longitude_deg: -45.85917610     # = 314.14082390 deg E
  height_m: 641.2032368

imu:
  port: sim                       # or /dev/ttyUSB0, COM3, socket://host:port, rfc2217://...
  baudrate: 38400
  bytesize: 8
  parity: N
  stopbits: 1
  timeout_s: 1.0
  native_rate_hz: 133.0           # continuous-mode output rate; lower rates are polled
  expected_serial: null           # a serial number here makes a run refuse any other unit
  units:                          # scaled-mode constants, by serial number or 'default'
    default:
      rate_range_dps: 200.0       # the -200 unit: +-200 deg/s
      g_range: 4.0                # +-4 g
      full_scale_factor: 1.5
      divisor: 32768.0            # 2^15 (some sheets use 32767)
      g_mps2: 9.80                # the unit's definition of 1 g

table:
  resource: sim                   # or TCPIP0::<address>::9878::SOCKET, GPIB0::1::INSTR
  framing: tcp                    # tcp: every reply has an 8-byte code/length header; gpib: none
  tcp_length_byteorder: little
  axes:                           # 53M-2B limits (thesis table 2.2); null limits = turns freely
    outer:                        # yaw, vertical
      number: 1
      max_rate_dps: 500.0
      max_accel_dps2: 275.02      # 4.8 rad/s^2
      position_min_deg: null
      position_max_deg: null
    middle:                       # pitch
      number: 2
      max_rate_dps: 750.0
      max_accel_dps2: 366.693     # 6.4 rad/s^2
      position_min_deg: null
      position_max_deg: null
    inner:                        # roll; the IMU sits at its centre
      number: 3
      max_rate_dps: 1000.0
      max_accel_dps2: 859.437     # 15 rad/s^2
      position_min_deg: null
      position_max_deg: null

mounting:
  imu_axes_at_zero: {x: N, y: E, z: D}   # table at (0, 0, 0): outer zero is true North
  misalignment_deg: {x: 0.0, y: 0.0, z: 0.0}
  angle_convention: yaw_pitch_roll_right_hand
