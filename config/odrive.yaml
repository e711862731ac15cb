# dad-hil rig with ODrive axes: config/default.yaml's rig, both motors on ODrive "CAN Simple"
# (firmware 0.5.x) axes in torque control (README "ODrive drives"). With bus.interface: embedded,
# `dad-hil run --config config/odrive.yaml` (and `--lockstep`) runs against two emulated axes.
# The load angle comes from a CANopen CiA 406 absolute encoder on the load (load_encoder: below,
# emulated too). Without one (load_encoder.profile: none) it is motor 1's through the gear, an
# approximation that holds only while motor 1's mesh is loaded (D-AD's preload keeps it so) and is
# then off by the half gap.

rig:
  pendulum:
    configuration: inverted
    kind: point
    mass_kg: 0.3
    length_m: 0.3
    viscous_friction_nms: 0.002
    initial_angle_rad: 0.1
    initial_velocity_rad_s: 0.0
  gear:
    ratio: 66.0
    efficiency: 1.0
    backlash_deg: 1.0
    stiffness_nm_per_rad: 300.0
    damping_nms: 0.2
    grab_friction_per_nm: 0.0
  motor:
    torque_constant_nm_per_a: 0.0234
    resistance_ohm: 2.32
    inductance_h: 0.00024
    rotor_inertia_kgm2: 1.1e-6
    viscous_friction_nms: 1.0e-6
    coulomb_friction_nm: 0.3e-3
    coulomb_smoothing_rad_s: 0.1
    friction_model: tanh
    stiction_friction_nm: 0.0
    stick_velocity_rad_s: 0.05
  drive:
    supply_voltage_v: 24.0
    current_limit_a: 3.0           # the axes' current limit (motor.config.current_lim)
    current_loop_bandwidth_hz: 1500.0
  sensors:
    load_encoder_cpr: 4000         # counts per load revolution (the CiA 406 encoder's 0x6001)
    motor_encoder_cpr: 4096        # the axes' encoder cpr; positions arrive as float32 turns
  substep_s: 0.0001

control:
  period_s: 0.001                  # 1 kHz: the controller's own schedule (ODrive has no SYNC)
  allocation: dad-constant
  preload_nm: 0.1
  gains:
    k1: 75.0
    k2: 15.0
    ki: 125.0
  velocity_filter_hz: 50.0
  estimator: fused
  friction_feedforward: true
  friction_compensation: velocity
  reference:
    type: step
    initial_rad: 0.1
    final_rad: 0.0
    step_time_s: 0.0
  duration_s: 60.0

bus:
  interface: embedded              # embedded = two emulated ODrive axes in this process
  channel: dad-hil
  bitrate: 1000000
  fd: false
  data_bitrate: 5000000
  max_load: 0.75                   # two axes + the CiA 406 encoder need 73.1 % worst case at 1 kHz
                                   # (check-config prints it); 70 % is the usual ceiling
  options: {}

drives:                            # one ODrive board: axis 0 and axis 1 (CAN Simple node ids)
  - name: drive1
    node_id: 0
    profile: odrive
  - name: drive2
    node_id: 1
    profile: odrive

load_encoder:                      # the load angle: a CiA 406 encoder, position value 0x6004 by TPDO1 on SYNC
  profile: cia406                  # none | cia406
  node_id: 16                      # its CANopen node id (ids 0x090, 0x190, 0x590/0x610, 0x710)
  counts_per_turn: 4000            # 0x6001, checked at start-up; must equal rig.sensors.load_encoder_cpr
                                   # eds: FILE names a vendor's EDS (default: the shipped cia406_encoder.eds)

realtime:
  feedback_deadline_fraction: 0.8
  stale_feedback_cycles: 10
  startup_timeout_s: 2.0
  sched_fifo_priority: 0
  cpu: -1
  gc_freeze: true
  spin_s: 0.0002

firmware:                          # the (emulated) axes
  watchdog_s: 0.1                  # axis.config.watchdog_timeout: no frame for this long -> WATCHDOG_TIMER_EXPIRED, IDLE
  heartbeat_s: 0.1                 # axis.config.can.heartbeat_rate_ms (ODrive's default 100 ms)
