# teleopd default configuration.
#
# Every gain and limit of the method (see docs/method.md for where the paper is ambiguous and what
# teleopd does there). Paper values come from Byun, Eom, Kim, "Haptic-Based Bilateral
# Teleoperation of Aerial Manipulator for Extracting Wedged Object with Compensation of Human
# Reaction Time", Tables I (haptic device) and II (UAM). SI units everywhere; each key names its unit.
# Gains given as a list are diagonal matrices; a full matrix (list of lists) is accepted too and
# must be symmetric positive definite.
# A site file (`--config FILE`) overlays this one key by key; `--set key.path=value` overlays both.

mode: proposed                     # proposed: recovery flight on detection | baseline: nominal only, detector in shadow

rates:
  base_hz: 500                     # scheduler base rate; every task rate below must divide it exactly
  haptic_hz: 500                   # haptic bus task: read -> torque observer, admittance, gripper -> write goals
  control_hz: 250                  # UAM laws (5)-(11), observers (10), detector (16), phase machine, autopilot setpoint
  arm_bus_hz: 50                   # UAM arm bus task: write the arm goals (6), read the arm state
  diagnostics_hz: 1                # /diagnostics/timing and /diagnostics/devices
  status_hz: 10                    # /autopilot/status, the status snapshot of the control socket, STATUS= to systemd
  control_sync: none               # none | mocap: phase-lock the control task's deadlines to mocap arrivals, so a pose is used and its setpoint sent right after it arrives (locks when the mocap rate divides the control rate)
  control_sync_delay_s: 0.0002     # with control_sync mocap: ticks run this long after a pose's arrival [s] (margin for arrival jitter; less than one control period)
  control_sync_slew: 0.005         # with control_sync mocap: largest phase step per pose, as a fraction of the control period (bounds the instantaneous rate change to 0.5 %)
  control_sync_wait_s: 0.0005      # with control_sync mocap: a tick that finds no new pose while the stream's spacing says one is due within this of its deadline waits for it, until deadline + this at most [s] (0: never; less than one control period), so a late pose is used by its own tick instead of the next one
  loop_wait: sleep                 # sleep | spin: on the real clock, the event loop waits for its next timer in one select() (sleep) or in 20 us slices (spin: keeps a core busy, for a core given to the daemon; timers wake closer to their deadlines)

uam:
  nominal_mass_kg: 2.5             # m^_t, nominal total mass (Table II)
  gravity_m_s2: 9.81               # g^, nominal gravity (Table II)
  teleop:                          # eq. (5): haptic tooltip displacement -> UAM body velocity
    v_max_m_s: [0.4, 0.4, 0.4]     # v_max x, y, z (Table II)
    p_h_max_m: [0.2, 0.2, 0.2]     # p_H,max x, y, z (Table II)
    axis_map: [0, 1, 2]            # body axis i is driven by haptic axis axis_map[i] (decision: identity)
    axis_sign: [1, 1, 1]           # +1 or -1 per body axis
    yaw_rate_max_rad_s: 0.5        # rate limit on the operator's yaw command from the ground station
  position_control:                # eq. (8)
    k_p: [4.0, 4.0, 8.0]           # K_P, 1/s^2 (Table II)
    k_d: [3.0, 3.0, 4.8]           # K_D, 1/s (Table II)
  takeover_brake_accel_m_s2: 1.5   # the take-over's nominal reference starts at the vehicle's velocity and brakes it to zero at this rate [m/s^2] (not the paper's): a vehicle taken over while moving (PX4's Land failsafe at 0.7 m/s down) stops along it (16 cm) instead of being yanked by eq. (8)'s D term toward a reference at rest. ~15 % of m^ g more thrust while braking; a take-over in hover carries only the velocity noise (~0.03 m/s, gone in 20 ms)
  thrust:                          # clamps of eq. (9)
    min_n: 5.0                     # lowest total thrust commanded in flight (never a motor cut)
    max_n: 45.0                    # highest total thrust commanded (DJI S500 with 4 x U3-KV700: ~48 N)
    tilt_max_rad: 0.5              # largest desired roll or pitch (29 deg)
  attitude:                        # eq. (11)
    k_r: [12.0, 12.0, 10.0]        # K_R, 1/s (Table II)
    body_rate_max_rad_s: [3.0, 3.0, 1.5]   # clamp of the body-rate setpoint per axis
  thrust_model:                    # total thrust F [N] -> PX4 normalised thrust [0, 1]
    hover_thrust_normalized: 0.5   # normalised thrust holding m^_t g^ in hover (PX4 MPC_THR_HOVER); F ~ u^2
  arm:                             # eq. (6): theta_A,d = [-roll, -pitch, map(theta_g)]
    haptic_gripper_open_rad: 0.0   # haptic gripper lever angle when the operator's hand is open
    haptic_gripper_closed_rad: 0.8 # haptic gripper lever angle fully squeezed
    uam_gripper_open_rad: 0.0      # UAM gripper servo angle fully open
    uam_gripper_closed_rad: 1.2    # UAM gripper servo angle fully closed (FR12-G101GM)
    joint_min_rad: [-1.2, -1.2, 0.0]   # software limits of the UAM arm goals (joint 1, joint 2, gripper)
    joint_max_rad: [1.2, 1.2, 1.2]    # upper limits; the gripper goal is clamped to [0, 1.2]

observers:                         # eq. (10), run as two instances (method.md item 7)
  control:                         # feeds eq. (8) and the haptic force feedback
    nu: 0.90                       # nu_c (paper), 0 < nu < 1; time constant nu / gamma = 0.9 s
    gamma_zeta: [1.0, 1.0, 1.0]    # Gamma_zeta (Table II)
    gamma_chi: [1.0, 1.0, 1.0]     # Gamma_chi (Table II)
  detection:                       # feeds the extraction detector (16)
    nu: 0.20                       # reduced "only for the estimation" (paper); time constant 0.2 s
    gamma_zeta: [1.0, 1.0, 1.0]    # Gamma_zeta (Table II); equal to Gamma_chi keeps the estimate a first-order lag
    gamma_chi: [1.0, 1.0, 1.0]     # Gamma_chi (Table II)
  gap_reinit_after_s: 0.1          # a gap in valid ticks up to this long is bridged (one exact step over it); a longer one re-initialises both observers at the next sample, keeping their estimates, and restarts the detector's quiet time [s] (= safety.mocap_timeout_s: a gap the setpoints survive is bridged)

detector:                          # eq. (16): Kalman filter over the detection observer's force
  threshold_n_s: 7.5               # f_dot threshold (Table II's 7.50, read as N/s: method.md item 12)
  trigger: decrease                # what meets the threshold: decrease (not eq. (16) as printed: -(f^ . f_dot^)/||f^||, the rate at which the force's norm falls) | norm (eq. (16): ||f_dot^||, a rising force fires it too). decrease: the same delay as norm on the standard plug pull (median / worst 34 / 38 ms vs 34 / 37 ms, seeds 0-9) and no detection before the release on a hard pull (norm: 10 of 10 seeds fire seconds early, mid-pull): bench/table3.py
  measurement_noise_n: 0.2         # R = this^2: std of the detection observer's force in hover
  rate_process_noise_n2_s3: 30.0   # spectral density of the white noise driving the force rate, tuned on the simulated mission with the accelerometer-aided detection velocity (docs/method.md "Detection delay", bench/detection.py): seeds 0-9, q 30 detects 30-37 ms after the release with the 60 s hover's largest statistic 3.8 N/s (2.0x under the threshold); q 20: 34-41 ms (2.3x); q 40: 29-35 ms (1.8x). With detection_velocity.source mocap use 20 (54-58 ms, 2.1x)
  rearm_below_n_s: 3.75            # the detector (re-)arms once the rate norm has stayed below this ...
  arm_after_quiet_s: 1.0           # ... for this long in nominal: at start-up (observers settling) and after a detection
  unarmed_warn_after_s: 10.0       # nominal flight under teleopd with the detector still unarmed this long is logged (detector_unarmed, with the force rate that kept it so), again every this long: no recovery can fly meanwhile

recovery:
  duration_s: 5.0                  # T_e, length of the recovery flight (Table II)
  max_entry_speed_m_s: 1.0         # the velocity v_e the recovery trajectory starts from is scaled down to this norm [m/s] (not the paper's): the operator flies at most v_max 0.4 m/s and v_e at the simulated plug pull: 0.21 m/s (seed 0); a momentary estimate beyond it (a bad pose) must not fling the reference
  force_compensation: keep         # what the control observer compensates from t_e on: keep (the paper: its estimate decays with nu_c, still compensating the vanished contact force) | zero (re-initialised to zero external force at t_e) | rebase (re-initialised at t_e to its free-flight bias, averaged before the grasp: a mass error stays compensated). Measured: docs/benchmarks.md (bench/table3.py); which to fly: docs/method.md
  rebase_average_s: 2.0            # time constant of the free-flight bias average for rebase [s]: the slow f^_c of hover and approach, averaged over ~2 s so its noise is ~0.1 of f^_c's
  rebase_grip_open_fraction: 0.5   # the bias is averaged only while the haptic gripper lever is below this fraction of its open-to-closed travel (no grasp: nothing held, nothing pulled on)

haptic:
  urdf: haptic_arm.urdf            # the device's URDF, relative to the folder of the file that sets it
  arm_joints: [j1, j2, j3, j4]     # the 4 arm joints, base to tip, in URDF names
  gripper_joint: gripper           # the gripper lever joint (locked in the arm model)
  tip_frame: tip                   # the tooltip frame O_H,E
  m_d: [0.2, 0.2, 0.2, 0.2]        # M_H,d, desired inertia, kg m^2 (Table I)
  d_d: [0.1, 0.5, 0.1, 0.1]        # D_H,d, desired damping, N m s/rad (Table I)
  k_i: [30.0, 30.0, 30.0, 30.0]    # K_I,H, operator torque observer gain, 1/s (Table I)
  k_fb: [3.0, 1.0, 7.5, 7.5]       # K_fb, recentering stiffness, N m/rad (Table I)
  k_recovery: [6.0, 2.0, 15.0, 15.0]   # K_recovery, 1/s (Table I)
  recovery_max_lead_rad: 0.1       # eq. (18) keeps each goal within this of the measured joint [rad] (not the paper's): a device held still is not wound up toward its limits. Above the lead of a device that follows (simulated mission: <= 0.063 rad) and about where the servos reach their torque cap (sim plant j1-j3: 3.56 N m / 40 N m/rad = 0.09 rad), past which more lead adds no pull, only a swing when let go
  observer_reinit_after_s: 0.03    # eq. (13): a gap in the readings up to this long is bridged by one step over it; a longer one re-initialises the observer (estimate from 0) [s]. At most 1 / max K_I (33 ms for Table I) so the bridging step never overshoots; about 15 reading periods at 500 Hz
  force_feedback_gain: 1.0         # scale of J^T f^_b in eq. (12) (method.md item 8)
  gripper:                         # eq. (15)
    k_d_g: 0.5                     # k_d,g, 1/s (Table I)
    k_fb_g: 8.0                    # k_fb,g, 1/s^2 (Table I)
    k_tau: 15.0                    # k_tau, rad/(N m s^2) (Table I)
  goal_rate_max_rad_s: 4.0         # per-joint rate limit of the goal sent to the servos (XM430: 4.8 rad/s)
  homing_tolerance_rad: 0.02       # with a calibrated home pose: the device is driven home at start-up (the UAM hovers) until every joint is this close [rad]
  homing_warn_after_s: 10.0        # homing that has not ended after this long is logged (haptic_homing_slow, with each joint's error), again every this long [s]

mocap_filter:                      # constant-velocity Kalman filter on the mocap position -> p, v
  position_noise_m: 0.0002         # std of one mocap position sample (a calibrated OptiTrack rigid body)
  acceleration_psd_m2_s3: 0.5      # spectral density of the white acceleration; lower: less velocity noise, more lag (a hovering UAM: ~1 m/s^2 changing over ~0.5 s). 0.5 against 2: mocap velocity noise 0.026 instead of 0.037 m/s at 120 Hz, the take-over's thrust noise 1.8 instead of 2.6 % of m^ g (seed 3). The gate below does not depend on it
  gate_sigma: 5.0                  # a pose whose innovation exceeds this many std of the estimate's own spread (prediction and sample, ~0.5 mm at 120 Hz), plus the motion allowances below, is rejected (the filter holds its prediction; mocap_pose_rejected). At 120 Hz with the values here: ~9 mm
  max_speed_m_s: 5.0               # a pose implying a faster motion from the last estimate is rejected [m/s] (a UAM in a mocap room: recoveries < 1.5 m/s, operator v_max 0.4 m/s)
  max_velocity_step_m_s: 0.7       # the gate allows for a velocity change this large within one frame [m/s]: a touchdown at PX4's MPC_LAND_SPEED (0.7 m/s) on stiff legs stops the vehicle between two poses (the simulated ground stops it in one step: innovation 5.7 mm at 120 Hz)
  max_accel_m_s2: 20.0             # and for an acceleration this large over the interval [m/s^2] (~2 g; what widens the gate after lost frames)
  reacquire_frames: 6              # this many consecutive poses consistent with each other (not with the filter: Motive re-solved the body), or the first ones at start / after a gap, (re-)initialise the filter; setpoints are withheld meanwhile (6 frames: 50 ms at 120 Hz)
  reinit_after_s: 0.1              # a pose captured longer than this after the last accepted one starts a re-initialisation (a lost stream, a stalled daemon) instead of an update [s] (= safety.mocap_timeout_s)

detection_velocity:                # the velocity the detection observer (nu 0.20) turns into the force the detector (16) tests (teleopd/estimation/aided_velocity.py)
  source: imu_aided                # imu_aided: mocap positions fused with the autopilot's accelerometer (PX4 HIGHRES_IMU), a tick without a reading degrades to mocap only | mocap: the control's mocap-filter velocity (the paper's "navigation using OptiTrack"). The control law always flies the mocap filter's
  accel_noise_m_s2: 0.35           # std of the accelerometer's noise after PX4's low-pass (vibration) [m/s^2]: PX4's default EKF2_ACC_NOISE; measure yours in hover (PX4 vehicle_imu_status.var_accel, or the recording's /uam/state.specific_force_m_s2); larger: a smoother, later velocity
  accel_noise_corner_hz: 30.0      # that noise's corner [Hz] (PX4 IMU_ACCEL_CUTOFF, default 30): with the std it sets the noise density std^2 / (pi f_c)
  bias_drift_m_s2: 0.03            # how far the accelerometer's bias (in W: tilt errors, calibration) may wander in 1 s [m/s^2]; its random walk density is this^2 per s
  initial_bias_m_s2: 0.3           # std of that bias when the filter starts [m/s^2] (a calibrated Pixhawk: a few 0.01, a tilted mount more)
  reset_sigma: 6.0                 # a mocap position further than this many std of the aided prediction on an axis restarts the aided filter and the detection chain (observer re-initialised, detector disarmed for arm_after_quiet_s): the accelerometer told a motion the positions do not show. Measured: a whole pull <= 3.4 sigma (the release <= 2.5), a 5 m/s^2 accelerometer offset 6-8 sigma in its 2nd frame, then 10-13
  reset_innovation_m: 0.02         # a mocap position this far from the aided prediction [m] restarts the aided filter from the mocap filter's estimate (detection_velocity_reset on /events); the mocap gate already refused outliers (~9 mm at 120 Hz)
  max_inputs: 64                   # accelerometer inputs kept between two mocap positions (one per control tick: 256 ms at 250 Hz); older ones are folded in (a mocap outage)
  max_reading_age_s: 0.02          # an accelerometer reading older than this is not used [s] (5 control ticks)
  fallback_after_s: 8.0            # the detector kept unarmed this long in nominal flight with this velocity (a vibrating accelerometer: its noise keeps the force rate above detector.rearm_below_n_s) -> the detection observer uses the mocap velocity for the rest of the run (detection_velocity_fallback on /events). Measured: accelerometer noise 1.0 m/s^2 never arms
  max_accel_m_s2: 20.0             # a reading implying a larger acceleration (W, gravity removed) is not used [m/s^2] (accel_reading_refused on /events): ~2 g, as mocap_filter.max_accel_m_s2; the plug's release is ~5 m/s^2

safety:
  mocap_timeout_s: 0.1             # a pose older than this is stale: no setpoint is sent
  attitude_timeout_s: 0.1          # an attitude older than this is stale: no setpoint is sent
  haptic_timeout_s: 0.05           # a haptic reading older than this is stale: teleop velocity is zero
  geofence:                        # a box in W (x, y, z; z up) the UAM reference never leaves; set your mocap room's in the site file
    min_m: [-2.0, -2.0, -0.2]      # lower corner [m]: 2 m behind / right of the origin (the plug-pull recoveries overshoot to x ~ -0.3); z 0.2 m under the ground (z = 0), so a reference pressed to the ground still lands the vehicle (K_P,z x 0.2 m x m^ ~ 4 N down) and the vehicle on the ground is inside
    max_m: [2.0, 2.0, 2.5]         # upper corner [m]: 2 m ahead / left (socket at x 0.95) and 2.5 m up (hover at 1 m); each above min_m
    margin_m: 0.3                  # a vehicle measured further than this [m] outside the box, while teleopd steers (OFFBOARD), is switched to hold once per excursion (teleopd status: geofence)

devices:                           # each chosen independently: sim | mock | a real driver
  haptic_bus:                      # the 4-DOF haptic arm with its gripper (5 servos, joints j1 j2 j3 j4 gripper)
    driver: sim                    # sim | mock | dynamixel (the keys below are the dynamixel driver's)
    port: /dev/u2d2_haptic         # serial device of the bus's U2D2 (udev symlink: systemd/99-teleopd-dynamixel.rules)
    baud_rate: 4000000             # bit/s; every servo's Baud Rate register must match (6 = 4 Mbps; factory 57600)
    ids: [1, 2, 3, 4, 5]           # servo ID per joint, in joint order (hardware: 1-4 joints, 5 gripper)
    models: [XM430-W350, XM430-W350, XM430-W350, XM430-W350, XM430-W350]   # expected model per joint; start-up fails on a mismatch
    operating_modes: [current_based_position, current_based_position, current_based_position, current_based_position, current_based_position]   # mode 5: position with a current cap, the current readable as operator torque
    sign: [1, 1, 1, 1, 1]          # +1/-1 per joint: joint angle = sign x servo angle + offset
    offset_rad: [0.0, 0.0, 0.0, 0.0, 0.0]   # joint angle [rad] when the servo reads its centre (raw 2048)
    torque_constant_nm_a: {XM430-W350: 1.78, XM540-W270: 2.41}   # N m per A per model (e-Manual stall points: 4.1 N m / 2.3 A, 10.6 N m / 4.4 A)
    current_limit_a: [2.0, 2.0, 2.0, 0.85, 0.85]   # Current Limit and Goal Current [A] per joint: the torque cap in mode 5 (as the sim's haptic plant)
    goal_rate_max_rad_s: [4.8, 4.8, 4.8, 4.8, 4.8]   # per-tick goal rate limit [rad/s] (XM430-W350 no-load speed at 12 V); the core limits first
    return_delay_time_us: 0        # Return Delay Time [us] written at start-up (factory 500 us costs a bus cycle)
    fast_sync_read: auto           # auto: FAST SYNC READ (0x8A) when every servo answers it, else SYNC READ | always | never
    hot_cycle: loop                # loop: a healthy bus's read and goal write run on the event loop (no thread hand-offs) | worker: always on the bus thread
    read_ahead: true               # with hot_cycle loop: the next read goes out with each goal write, so a tick never waits a round trip; readings are then up to one period old (their stamps say so)
    reply_timeout_s: 0.004         # wait for a hot-loop reply beyond its wire time [s] (2 x 1 ms USB latency timer + margin)
    read_wait_timeout_s: 0.006     # read() waits this long for the bus thread, then returns the last reading as invalid [s]
    retry_period_s: 0.05           # a servo that stopped answering is probed alone at most this often [s] (the others keep their rate)
    retry_timeout_s: 0.002         # reply timeout of one such probe [s]
    fault_after_s: 0.2             # a servo stale this long puts the bus in fault and the safe state [s]
    startup_tries: 3               # pings per servo at start-up before it is declared missing
    reboot_on_hardware_error: false   # reboot a servo whose Hardware Error Status is set (start-up and probes); false: fail / stay stale
    stop_torque: "off"             # stop state on close: off (the person is free) | hold
    fault_action: torque_off       # safe state on fault: torque_off (the person is free) | hold (keep the last goal)
    resume_after_fault: true       # when every servo answers again: torque back on at goal = present (false: stay in the safe state)
    latency_timer_check: warn      # USB latency timer above latency_timer_max_ms at start-up: warn | fail | ignore
    latency_timer_max_ms: 1        # ms; FTDI default is 16 ms (about 60 Hz round trips)
    limit_tolerance_rad: 0.05      # start-up fails when a joint lies further than this [rad] outside its limits
    bus_watchdog_s: 0.1            # servo-side Bus Watchdog [s]: with no packet for this long a servo stops where it is (a hung daemon never leaves the device driving toward a stale goal); 0 off, else 0.04-0.1 in 0.02 steps
    calibration:                   # written by `teleopd calibrate haptic --out SITE.yaml`; null: not calibrated
      joint_min_rad: null          # measured lower end of each joint's range [rad] (narrows the software limits)
      joint_max_rad: null          # measured upper end of each joint's range [rad]
      home_rad: null               # measured home pose [rad]; null: the pose at start-up is the home pose
  arm_bus:                         # the UAM arm: 2 joints and the gripper (3 servos, joints joint1 joint2 gripper)
    driver: sim                    # sim | mock | dynamixel (the keys below are the dynamixel driver's)
    port: /dev/u2d2_arm            # serial device of the bus's U2D2 (udev symlink: systemd/99-teleopd-dynamixel.rules)
    baud_rate: 4000000             # bit/s; every servo's Baud Rate register must match (6 = 4 Mbps; factory 57600)
    ids: [1, 2, 3]                 # servo ID per joint (hardware: 1 joint 1, 2 joint 2, 3 gripper)
    models: [XM540-W270, XM430-W350, XM430-W350]   # expected model per joint; start-up fails on a mismatch
    operating_modes: [position, position, position]   # mode 3: single-turn position control within the position limits
    sign: [1, 1, 1]                # +1/-1 per joint: joint angle = sign x servo angle + offset
    offset_rad: [0.0, 0.0, 0.0]    # joint angle [rad] when the servo reads its centre (raw 2048)
    torque_constant_nm_a: {XM430-W350: 1.78, XM540-W270: 2.41}   # N m per A per model (e-Manual stall points: 4.1 N m / 2.3 A, 10.6 N m / 4.4 A)
    current_limit_a: [4.0, 2.0, 1.0]   # Current Limit [A] per joint (e-Manual: bounds current modes; position mode is bounded by PWM Limit)
    goal_rate_max_rad_s: [3.1, 4.8, 4.8]   # per-tick goal rate limit [rad/s] (no-load speeds at 12 V: XM540-W270, XM430-W350)
    return_delay_time_us: 0        # Return Delay Time [us] written at start-up (factory 500 us costs a bus cycle)
    fast_sync_read: auto           # auto: FAST SYNC READ (0x8A) when every servo answers it, else SYNC READ | always | never
    hot_cycle: loop                # loop: a healthy bus's read and goal write run on the event loop (no thread hand-offs) | worker: always on the bus thread
    read_ahead: true               # with hot_cycle loop: the next read goes out with each goal write, so a tick never waits a round trip; readings are then up to one period old (their stamps say so)
    reply_timeout_s: 0.004         # wait for a hot-loop reply beyond its wire time [s] (2 x 1 ms USB latency timer + margin)
    read_wait_timeout_s: 0.01      # read() waits this long for the bus thread, then returns the last reading as invalid [s]
    retry_period_s: 0.1            # a servo that stopped answering is probed alone at most this often [s]
    retry_timeout_s: 0.002         # reply timeout of one such probe [s]
    fault_after_s: 0.5             # a servo stale this long puts the bus in fault and the safe state [s]
    startup_tries: 3               # pings per servo at start-up before it is declared missing
    reboot_on_hardware_error: false   # reboot a servo whose Hardware Error Status is set (start-up and probes); false: fail / stay stale
    stop_torque: hold              # stop state on close: hold (the arm keeps its last goal) | off
    fault_action: hold             # safe state on fault: hold (no new goals; the servos keep the last one) | torque_off
    resume_after_fault: true       # when every servo answers again: goals flow again from the last goal
    latency_timer_check: warn      # USB latency timer above latency_timer_max_ms at start-up: warn | fail | ignore
    latency_timer_max_ms: 1        # ms; FTDI default is 16 ms
    limit_tolerance_rad: 0.05      # start-up fails when a joint lies further than this [rad] outside uam.arm.joint_*_rad
    bus_watchdog_s: 0              # servo-side Bus Watchdog [s], off: the arm's stop and fault states hold anyway and a stalled daemon leaves it at most one rate-limited step from where it is (0.04-0.1 arms it)
    calibration:                   # optional measured ranges, as for the haptic bus; null: not calibrated
      joint_min_rad: null          # measured lower end of each joint's range [rad]
      joint_max_rad: null          # measured upper end of each joint's range [rad]
      home_rad: null               # measured home pose [rad] (informational for the arm)
  autopilot:                       # the Pixhawk (PX4 offboard); mavlink keys below apply with driver: mavlink
    driver: sim                    # sim | mock | mavlink (PX4 over MAVLink 2, drivers/mavlink)
    url: "udpin:0.0.0.0:14540"     # pymavlink connection string: udpin:HOST:PORT (PX4 SITL onboard port 14540), udpout:HOST:PORT, or serial /dev/ttyACM0,921600
    system_id: 1                   # teleopd's MAVLink system id: the vehicle's (a companion shares it; PX4 default 1)
    component_id: 191              # teleopd's component id: MAV_COMP_ID_ONBOARD_COMPUTER (common.xml)
    heartbeat_timeout_s: 2.0       # s; link lost after this long without an autopilot HEARTBEAT (2 missed at 1 Hz)
    command_timeout_s: 0.5         # s; wait per COMMAND_LONG try for its COMMAND_ACK (PX4 answers in ms)
    command_retries: 2             # re-sends after the first try (3 tries, 1.5 s in all: inside the 2 s stop budget)
    mocap_message: odometry        # mocap pose to EKF2: odometry (ODOMETRY, PX4 >= 1.14) | vision_position_estimate
    world_frame: flu               # what W is: flu (the mocap room's z-up frame -> MAV_FRAME_LOCAL_FRD) | enu (-> LOCAL_NED)
    stop_action: hold              # on stop, when teleopd was steering (armed, OFFBOARD): hold | land
    signing_key_file: ""           # MAVLink 2 signing key file (64 hex digits); empty: signing off
    attitude_rate_hz: 250.0        # Hz; ATTITUDE rate asked of PX4 (SET_MESSAGE_INTERVAL): the control rate (PX4 onboard default 100); 0: leave it
    attitude_target_rate_hz: 50.0  # Hz; ATTITUDE_TARGET rate asked of PX4 (the thrust it flies, for a bumpless take-over; PX4 onboard default 10); 0: leave it
    thrust_max_age_s: 0.25         # s; the attitude reading's thrust_normalized is NaN when the newest ATTITUDE_TARGET is older than this (2.5 periods at PX4's 10 Hz default)
    imu_rate_hz: 250.0             # Hz; HIGHRES_IMU rate asked of PX4 (the accelerometer's specific force, for the extraction detector's velocity; PX4 sends at most one per IMU_INTEG_RATE sample, default 200 Hz; onboard default 50); 0: not asked and not used (the detector falls back to the mocap-only velocity)
    imu_max_age_s: 0.02            # s; the attitude reading's specific_force_m_s2 is None when the newest HIGHRES_IMU is older than this (4 periods at PX4's 200 Hz IMU_INTEG_RATE)
  mocap:                           # the UAM rigid body from OptiTrack Motive (facts: shared/protocols/natnet.md)
    driver: sim                    # sim | mock | natnet (the keys below are the natnet driver's)
    server_address: 127.0.0.1      # IPv4 of the Motive PC (site-specific: set it in the site file; loopback = emulator)
    local_address: ""              # this machine's IPv4 on the mocap network; "" = the one routing to the server
    connection: multicast          # multicast | unicast: must match Motive's Transmission Type (Motive default multicast)
    multicast_group: 239.255.42.99 # Motive's default multicast group (Data Streaming pane)
    command_port: 1510             # UDP port Motive listens on for requests (Motive default)
    data_port: 1511                # UDP port Motive streams frames from / to (Motive default)
    rigid_body_id: 1               # Streaming ID of the UAM rigid body in Motive (Motive numbers assets from 1)
    up_axis: y                     # y: Motive's default Y-up stream, converted to teleopd's Z-up | z: Motive set to Z-up
    connect_timeout_s: 1.0         # s to wait for NAT_SERVERINFO after each NAT_CONNECT
    connect_tries: 3               # NAT_CONNECT attempts at start-up before giving up (DriverTimeoutError)
    keepalive_interval_s: 1.0      # s between NAT_KEEPALIVEs in unicast (Motive drops silent clients after a few s)
    reconnect_after_s: 2.0         # s without a frame after which NAT_CONNECT is sent again (safe; re-registers unicast)
    lost_after_s: 0.25             # s without a frame -> health lost (30 frames at 120 Hz)
    late_after_s: 0.05             # s without a frame -> health degraded, frames late (6 frames at 120 Hz)
    max_latency_s: 0.05            # s capture-to-arrival above which health is degraded (Motive + network: ~5-15 ms)
    echo_interval_s: 1.0           # s between NAT_ECHOREQUESTs that map Motive's clock onto ours; 0 = frames only
    clock_window_s: 10.0           # s of clock-map samples kept (follows clock drift: 50 ppm -> 0.5 ms per window)
    bad_packet_log_interval_s: 5.0 # s between log lines about dropped datagrams (counts are kept for each one)

recorder:
  queue_size: 65536                # messages buffered between the loops and the writer thread

service:                           # teleopd as a daemon (teleopd start/stop/status/ctl/console)
  control_socket: ""               # empty: $RUNTIME_DIRECTORY/control.sock, else /run/teleopd/control.sock, else $XDG_RUNTIME_DIR/teleopd/control.sock
  socket_group: ""                 # group (besides the owner) allowed to command the daemon; empty: the daemon's own group
  max_request_bytes: 4096          # longest control request line accepted; longer ones get an error reply
  request_timeout_s: 5.0           # s a connection may stay without sending a complete request (after connecting or its last reply), then closed
  max_clients: 32                  # connections served at once; at the cap the longest-idle one is closed to make room for a new one
  max_clients_per_peer: 8          # connections one process (SO_PEERCRED pid) may hold; < max_clients, so one client cannot fill the server
  max_connections_per_s: 100       # connections served per second, all processes together; more are refused at once (counted, one log line per 5 s)
  max_connections_per_peer_per_s: 20   # connections served per second from one process (the console polls at 10/s); < max_connections_per_s
  recording_dir: ""                # one MCAP per run; empty: $STATE_DIRECTORY, else /var/lib/teleopd, else the user data dir
  recording_max_total_bytes: 20000000000   # oldest recordings deleted beyond this total (20 GB), never the current one
  start_timeout_s: 30.0            # `teleopd start` waits this long for the daemon to report ready
  stop_timeout_s: 20.0             # `teleopd stop` waits this long for the recording to be finished
  realtime:                        # the loops' threads (event loop, Dynamixel bus workers), set at start before READY; the recorder's writer and the logging stay normal
    policy: none                   # none | fifo | rr: SCHED_FIFO/SCHED_RR needs LimitRTPRIO= or CAP_SYS_NICE (systemd/teleopd.service); refused: exit 1. Not with rates.loop_wait: spin
    priority: 50                   # 1-99: the real-time priority with fifo/rr (a PREEMPT_RT kernel runs its IRQ threads, the serial adapter's among them, at 50)
    cpus: []                       # CPU numbers the loops' threads run on (sched_setaffinity), e.g. [2, 3]; empty: every CPU. Isolate them (isolcpus=) for the full effect
    lock_memory: false             # mlockall(MCL_CURRENT | MCL_FUTURE): no page fault inside a tick; needs LimitMEMLOCK=infinity (or CAP_IPC_LOCK)
    gc: default                    # default | freeze: after start-up the live objects are frozen out of the collector (gc.freeze) and the oldest generation's threshold raised so a full collection never runs inside a tick
  foxglove:                        # live view: every recorded topic served over the Foxglove WebSocket protocol (same JSON schemas as the MCAP), with run, start and sim --realtime (never on virtual time)
    enabled: false                 # off by default: a flight needs no live view; when on and the port cannot be bound, the flight goes on without it (logged, status foxglove.error)
    host: 127.0.0.1                # address the server listens on: 127.0.0.1 for this machine only (an ssh tunnel), 0.0.0.0 to serve the ground network
    port: 8765                     # TCP port (Foxglove's default): open ws://HOST:8765 in Foxglove (Open connection -> Foxglove WebSocket)
    max_rate_hz: 50.0              # most messages a second sent per topic (a plot needs no more; /events never thinned; the recording keeps every message); 10000: every message
