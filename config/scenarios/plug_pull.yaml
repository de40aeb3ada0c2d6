# The paper's plug-pulling experiment (method.md "Scenario"), simulated.
# `sim:` is the simulated world (drivers/sim, parsed by drivers.sim.params.SimParams.from_mapping);
# every value here equals SimParams.defaults(). The whole flight arc: on the ground, disarmed; the
# operator's console (below) arms, takes off, takes over in OFFBOARD, and lands at the end. For a bench
# that starts in the air under teleopd: --set sim.autopilot.start=air_offboard --set console.actions=[]
# --set sim.duration_s=22.
# Units are in the key names.
sim:
  duration_s: 40.0                # length of the run: take-off near 1.5 s, take-over near 8 s, the release near 25 s, T_e = 5 s of recovery, landing from 34 s, disarmed by 38 s
  physics_step_s: 0.001           # fixed integration step of the world (UAM, plug, UAM arm, operator clock)
  gravity_m_s2: 9.81              # true gravity of the world, along -z of W
  uam:                            # translational plant, paper Eq. (3), with PX4-like lags
    mass_kg: 2.7                  # true total mass (the controller's nominal m^ is 2.5: a 8 % model error)
    drag_n_s_m: 0.3               # linear aerodynamic drag per axis
    thrust_max_n: 48.0            # collective thrust limit: 4 motors x ~12 N (U3-KV700, 11-inch props, 4S)
    thrust_time_constant_s: 0.03  # first-order lag from commanded to applied thrust (ESC + rotor spin-up)
    rate_time_constant_s: 0.05    # first-order lag of the body rates behind their setpoint (PX4 rate loop)
    start_position_m: [0.0, 0.0, 1.0]  # hover start point in W (the world starts level, at rest, F = m g)
    start_yaw_rad: 0.0            # start heading (0: body x = world x, toward the socket)
    ground_height_m: 0.0          # flat ground: a falling vehicle stops here
    attitude_noise_rad: 0.001     # white noise (std) on the Euler angles the autopilot reports
  motors:                         # the UAM's motors as PX4 drives them: normalised thrust -> newtons (drivers/sim/motors.py)
    count: 4                      # motors sharing the collective thrust (a quadrotor)
    thrust_full_command_n: 24.525 # static thrust of one motor at full command; 4 x 24.525 N hovers 2.5 kg at command 0.5
    curve_quadratic_fraction: 1.0 # thrust curve T = T_full (a m^2 + (1 - a) m) of the motor command m; 1: thrust ~ command^2
    thr_mdl_fac: 0.0              # PX4 THR_MDL_FAC: the mixer solves f m^2 + (1 - f) m = u for m (PX4 default 0: m = u)
  uam_arm:                        # 3 servos: arm joint 1, arm joint 2, gripper (closing = increasing angle)
    time_constant_s: 0.05         # first-order lag of each joint behind its goal (Dynamixel position loop)
    velocity_limit_rad_s: 4.0     # joint speed limit (XM430 no-load ~4.8 rad/s, XM540 ~3.1 rad/s)
    start_rad: [0.0, 0.0, 0.0]    # start joint angles (gripper open)
    stiffness_nm_rad: 8.0         # effort proxy: reported effort = clip(k (goal - q), +-torque_limit)
    torque_limit_nm: [10.6, 4.1, 4.1]  # XM540-W270, XM430-W350, XM430-W350 stall torques at 12 V
    gripper_offset_body_m: [0.35, 0.0, -0.15]  # gripper point from the centre of mass, yaw frame (arm keeps it level)
    gripper_closed_rad: 0.4       # the gripper holds the plug at or above this joint angle
  plug:                           # breakaway plug in a fixed socket (110 V socket on a stand)
    socket_position_m: [0.95, 0.0, 0.85]  # socket in W: 0.6 m ahead of the start gripper point, same height
    normal_world: [-1.0, 0.0, 0.0]  # outward unit normal: pulling along it (back, -x) extracts the plug
    capture_radius_m: 0.04        # the closed gripper captures the plug within this distance of the socket
    stiffness_n_m: 1500.0         # link stiffness while held (10 N at 6.7 mm)
    damping_n_s_m: 30.0           # link damping while held
    withdrawal_force_n: 10.0      # the plug comes out when the pull along the normal exceeds this
  haptic:                         # haptic arm: URDF forward dynamics + 5 XM430-W350 in current-based position mode
    arm_joint_names: [j1, j2, j3, j4]  # URDF joints of the 4-DOF arm, in teleopd's order
    gripper_joint_name: gripper   # URDF joint of the squeeze lever (locked in the arm model, simulated apart)
    tip_frame_name: tip           # URDF frame of the tooltip O_H,E where the hand acts
    home_rad: [0.0, 0.0, 0.0, 0.0]  # start pose, at rest (non-singular for config/haptic_arm.urdf)
    gripper_home_rad: 0.0         # start lever angle (open)
    torque_enabled_at_start: true # servos hold the home pose from t = 0
    kp_nm_rad: [40.0, 40.0, 40.0, 8.0]  # servo P gain: stiff against a hand (default XM P gain ~19 N m/rad at full PWM)
    ki_nm_rad_s: [30.0, 30.0, 30.0, 30.0]  # servo I gain (Position I Gain): removes the sag under the arm's weight
    kd_nm_s_rad: [0.8, 1.0, 0.8, 0.06]  # servo damping (~ XM430 back-EMF 4.1 N m / 4.8 rad/s); j4 kept explicit-stable
    gripper_kp_nm_rad: 4.0        # lever servo P gain
    gripper_ki_nm_rad_s: 20.0     # lever servo I gain
    gripper_kd_nm_s_rad: 0.02     # lever servo damping (integrated implicitly)
    current_limit_a: [2.0, 2.0, 2.0, 0.85]  # Goal Current caps per arm servo (torque cap = current x k_t)
    gripper_current_limit_a: 0.85 # Goal Current cap of the lever servo
    torque_constant_nm_a: 1.78    # XM430-W350: 4.1 N m at 2.3 A stall (shared/protocols/dynamixel.md)
    current_unit_a: 0.00269       # Present Current resolution: the measured effort is quantised to this x k_t
    effort_noise_nm: 0.01         # white noise (std) on the measured effort, ~2 current units
    urdf_damping_scale: 1.0       # multiplies the URDF joint damping (viscous friction); 0 removes it
    limit_stop_stiffness_nm_rad: 50.0  # spring of the mechanical stops beyond the URDF position limits; 0 = none
    limit_stop_damping_nm_s_rad: 0.1   # damping of the mechanical stops
    step_multiple: 2              # the haptic arm is integrated every 2 physics steps (2 ms): halves its cost
  operator:                       # the scripted person at the haptic device
    update_period_s: 0.01         # operator decisions (phase, intent, correction, tremor) every 10 ms
    hand_stiffness_n_m: 100.0     # hand spring toward the target point (relaxed grip)
    hand_damping_n_s_m: 20.0      # hand damping (a human arm's endpoint damping is ~5-30 N s/m)
    grip_stiffness_n_m: 400.0     # hand spring once the person reacts: a firm grip holding against the force feedback (co-contracted arm: a few hundred N/m)
    max_hand_force_n: 25.0        # the person's effort limit: the hand force never exceeds this
    tremor_std_n: 0.05            # hand tremor force (std per axis)
    tremor_bandwidth_hz: 8.0      # tremor corner frequency (first-order low-pass of white noise)
    intent_feedforward: 4.0       # target = home + 4 x intent + correction (the person knows the device is stiff)
    integral_gain_1_s: 1.5        # integral correction rate on (intent - actual p_H)
    integral_limit_m: 0.3         # bound of the integral correction per axis
    hover_duration_s: 3.0         # hands on, no intent, from the take-over (the person waits for the vehicle to settle under teleopd)
    approach_gain_m_per_m: 0.4    # intended p_H per metre of gripper-to-socket error (seen by the person)
    approach_limit_m: 0.06        # bound of the intended p_H per axis while approaching
    approach_done_distance_m: 0.02  # approach ends when the gripper is this close to the socket ...
    approach_done_speed_m_s: 0.03   # ... and slower than this
    grasp_duration_s: 1.0         # squeeze at least this long, until the plug is held
    squeeze_torque_nm: 0.4        # finger torque on the haptic gripper lever (closes it to ~0.75 rad)
    squeeze_ramp_s: 0.2           # time to reach the full squeeze
    pull_rate_m_s: 0.02           # intended p_H along the socket normal grows at this rate ...
    pull_limit_m: 0.04            # ... up to this (the plug force then ramps at ~3-3.5 N/s)
    reaction_time_s: 0.25         # the person keeps pulling until this long after the release (simple reaction times 0.15-0.30 s: Kosinski, "A Literature Review on Reaction Time", after Welford 1980)
    return_time_s: 2.0            # then brings p_H back to zero over this long (`return`, paper VI-D: p_H "slowly returns to 0"), then `done`
  mocap:                          # OptiTrack-like pose of the UAM body
    rate_hz: 120.0                # capture rate
    latency_s: 0.008              # capture-to-arrival delay
    position_noise_m: 0.0002      # white noise (std) per axis on the position (OptiTrack rigid body: ~0.1-0.3 mm)
    attitude_noise_rad: 0.002     # white noise (std) per Euler angle before the quaternion
  autopilot:                      # the simulated PX4 (in-process sim autopilot) and its safety pilot
    start: ground                 # ground: landed, motors off, disarmed in POSCTL (the whole flight arc) | air_offboard: in flight at uam.start_position_m, armed in OFFBOARD (benches)
    takeoff_altitude_m: 1.0       # MIS_TAKEOFF_ALT: a takeoff climbs this far above home (the ground): 1.0 hovers at the stand's start point
    offboard_loss_timeout_s: 0.5  # COM_OF_LOSS_T: setpoints missing this long -> PX4's offboard-loss failsafe (PX4 default 1 s)
    pilot: []                     # the safety pilot's RC actions: [{at_s, mode: POSCTL, stick_velocity_m_s: [x, y, z], for_s}]; empty: never touches the RC
  faults: []                      # faults to rehearse at the device edge (drivers/sim/faults.py): [{at_s, kind, ...}], kinds mocap_offset (offset_m, frames), mocap_replay (age_s, frames), mocap_gap, stall, servo_silent (bus, ids), autopilot_link_loss (duration_s); empty: none
console:                          # the operator's console, scripted (teleopd/console_script.py): `teleopd ctl` commands in order
  actions:
    - {command: arm, at_s: 1.0}   # the pilot has checked the vehicle; the operator arms (PX4 disarms by itself 10 s later without a takeoff)
    - {command: takeoff, after_s: 0.5}   # AUTO.TAKEOFF to sim.autopilot.takeoff_altitude_m, then AUTO.LOITER
    - {command: offboard, when: {autopilot_mode: LOITER, landed_state: in_air}, for_s: 2.0, timeout_s: 20.0}  # the take-over, once it has hovered 2 s
    - {command: land, after_s: 26.0}   # the mission done (grasp, pull, recovery, 5 s of nominal): AUTO.LAND, auto-disarm on touchdown
# teleopd overrides below
