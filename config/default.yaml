# dad-hil default rig: the emulated Drive-Anti-Drive pendulum rig of docs/design.md §3.
# Units are in the key names. Every run of `dad-hil simulate|compare|run|emulate` reads
# this file unless --config names another. `dad-hil check-config FILE` validates a file.

rig:
  pendulum:
    configuration: inverted        # inverted (upright, unstable; the paper's rig) | hanging
    kind: point                    # point (mass at length_m) | rod (uniform rod of length_m)
    mass_kg: 0.3
    length_m: 0.3
    viscous_friction_nms: 0.002    # load-side viscous friction b_L [N·m·s/rad]
    initial_angle_rad: 0.1
    initial_velocity_rad_s: 0.0
  gear:
    ratio: 66.0                    # motor turns per load turn, N
    efficiency: 1.0                # 0 < η ≤ 1, applied against the direction of power flow
    backlash_deg: 1.0              # total gap 2α, measured at the load
    stiffness_nm_per_rad: 300.0    # mesh stiffness k (load side)
    damping_nms: 0.2               # mesh damping c (load side), never allowed to pull
    grab_friction_per_nm: 0.0      # paper's k_g: extra load friction k_g·τ_g·ω from the opposed preload
  motor:                           # both motors are identical (maxon RE 25 class)
    torque_constant_nm_per_a: 0.0234
    resistance_ohm: 2.32
    inductance_h: 0.00024
    rotor_inertia_kgm2: 1.1e-6
    viscous_friction_nms: 1.0e-6
    coulomb_friction_nm: 0.3e-3
    coulomb_smoothing_rad_s: 0.1   # tanh(ω/ω_s) smoothing of Coulomb friction, motor side (≈1 rpm)
    friction_model: tanh           # tanh (smooth, no true stiction: creeps under any torque) |
                                   # karnopp (true stiction: stuck below stiction_friction_nm)
    stiction_friction_nm: 0.0      # karnopp break-away torque T_s (motor side); 0 = the Coulomb value
    stick_velocity_rad_s: 0.05     # karnopp stick band |ω| < this (motor side)
  drive:
    supply_voltage_v: 24.0
    current_limit_a: 3.0
    current_loop_bandwidth_hz: 1500.0
  sensors:
    load_encoder_cpr: 4000         # counts per load revolution
    motor_encoder_cpr: 4096        # counts per motor revolution
  substep_s: 0.0001                # fixed physics step; must divide control.period_s

control:
  period_s: 0.001                  # 1 kHz SYNC / control cycle
  allocation: dad-constant         # single | dad-constant | dad-fading (bias fades with demand)
  preload_nm: 0.1                  # τ_g at the load, used by dad-constant and dad-fading
  gains:                           # error dynamics λ³ + k2 λ² + k1 λ + ki = (λ + 5)³
    k1: 75.0                       # [1/s²]  (with ki = 0, k1 = 25, k2 = 10 gives ω_n = 5, ζ = 1)
    k2: 15.0                       # [1/s]
    ki: 125.0                      # [1/s³]  integral of the error; 0 disables it
  velocity_filter_hz: 50.0         # low-pass on the finite-difference velocities
  estimator: fused                 # fused (motor encoders through the gear, zeros calibrated on load-encoder
                                   # edges) | load-encoder (the load encoder alone, the previous estimator)
  friction_feedforward: true       # feed the motors' nameplate Coulomb friction (and stiction) forward
  friction_compensation: velocity  # velocity (each motor's measured velocity) | reference (ṙ; zero at rest)
  reference:
    type: step                     # step | sine | chirp
    initial_rad: 0.1
    final_rad: 0.0
    step_time_s: 0.0
  duration_s: 60.0

# --- the bus and the drives (dad-hil run / emulate) ------------------------------------------
bus:
  interface: embedded              # embedded = emulator in this process (no hardware); auto = python-can's
                                   # own configuration (CAN_INTERFACE, ~/.canrc); or any
                                   # python-can interface: socketcan, pcan, kvaser, gs_usb, slcan, virtual...
  channel: dad-hil                 # e.g. vcan0 / can0 for socketcan, PCAN_USBBUS1 for pcan
  bitrate: 1000000                 # the schedule's worst-case load is checked against this
  fd: false
  data_bitrate: 5000000            # CAN FD data phase, when fd: true
  max_load: 0.7                    # refuse a schedule whose worst-case bus load exceeds this
  options: {}                      # passed to python-can's Bus(...) as keyword arguments

drives:                            # drive (pushes +) and anti-drive (pushes −); each may also say
                                   # profile: native (dad-hil's DBC, the default) | cia402 (CANopen
                                   # CiA 402 cyclic synchronous torque; one profile for all drives)
                                   # and, for cia402, eds: FILE (default: the shipped cia402_drive.eds)
  - name: drive1
    node_id: 1
  - name: drive2
    node_id: 2

realtime:
  feedback_deadline_fraction: 0.8  # wait for feedback until this fraction of the period after SYNC
  stale_feedback_cycles: 10        # this many cycles in a row without fresh feedback: safe stop
  startup_timeout_s: 2.0           # every drive must report ENABLED within this time
  sched_fifo_priority: 0           # > 0: try SCHED_FIFO at this priority (warns if not permitted)
  cpu: -1                          # >= 0: pin the loop to this CPU (warns if not permitted)
  gc_freeze: true                  # gc.freeze() + gc.disable() while the loop runs
  spin_s: 0.0002                   # sleep until this long before each deadline, then spin

firmware:                          # the (emulated) drives
  watchdog_s: 0.1                  # no valid setpoint for this long: zero current, WATCHDOG fault.
                                   # 100 ms survives the 30-70 ms scheduling stalls of a shared VM;
                                   # on a real-time kernel with real drives use 10-20 ms.
  heartbeat_s: 0.1                 # STATUS frame period

faults: []                         # faults injected on purpose into the emulated drives (README, Safety), e.g.
                                   # - {kind: drop-feedback, drive: drive1, start_cycle: 200, duration_cycles: 20}
                                   # kinds: drop-feedback delay-feedback duplicate-feedback corrupt-feedback
                                   # frozen-feedback encoder-glitch overcurrent supply-sag reboot stall babble error-frames

identify:                          # dad-hil identify: commissioning experiments (load side, θ = 0 hanging down)
  window_rad: 0.7                  # |load angle| beyond this: safe stop (both currents zero), one line
  current_limit_a: 1.5             # no experiment commands more (≤ rig.drive.current_limit_a)
  max_time_s: 30.0                 # an experiment planned longer than this is refused
  backlash_travel_rad: 0.03        # reversal amplitude (motor angle / N); must exceed half the gap
  backlash_speed_rad_s: 0.02       # slow: the hysteresis is read quasi-statically
  sweep_amplitude_rad: 0.5         # friction/gravity: constant-speed sweeps over ±this
  sweep_speeds_rad_s: [0.3, 0.6, 1.2]
  sweep_acceleration_rad_s2: 6.0   # ramps between the constant-speed segments
  swing_angle_rad: 0.3             # inertia: released from here, swings freely (motors in their gaps)
  swing_time_s: 6.0
