# manip_observer: the live setup of every node, replay_bag and identify_model: the paper's
# (section V) but for the controller's gains (config/paper.yaml has the paper's own).
# Units: SI (rad, rad/s, N m, kg m^2, s, Hz). Per-joint lists take one value per joint in the
# order of `joints`, or one value for all joints.
/**:
  ros__parameters:
    # joints: the estimated joints, in the order of every vector and effort command.
    #   Not set here: default every movable joint of the URDF, in URDF order.
    urdf_path: ''                # '' = the shipped PUMA-560 links 2-3 URDF
    rotor_inertia: [4.71, 0.83]  # kg m^2, im1 and im2 of the paper (PUMA URDF only)
    sample_period: 0.0066666666666666671  # s, the sensor's Delta (1/150) gains are checked at
    position_noise_stddev_deg: 0.0818  # degrees, the sensor's sigma (section V.B)
    model_params: ''             # a MODEL.yaml of identify_model; '' = the URDF's own values
    # s: the extra loop delay the gains must take twice over (runtime.loop_margin); 0 = off
    max_loop_delay: 0.015
    # Hz: the controller's rate (its timer, a lockstep arm's control ticks), shared: the
    #   observer checks its loop at the rate the controller runs
    control_rate: 250.0

sim_arm:
  ros__parameters:
    publish_rate: 150.0          # Hz, potentiometer sampling (section V.B)
    physics_rate: 1500.0         # Hz, a common multiple of 150 and 250
    # noise_stddev_deg: degrees, sigma of the potentiometer noise; unset = follows
    #   position_noise_stddev_deg above
    quantization_bits: 0         # 0 = none; 12 = the paper's A/D converter
    noise_model: gaussian        # gaussian | student_t | spikes | coloured (each of sigma above)
    student_t_dof: 3.0           # student_t: degrees of freedom (> 2)
    spike_probability: 0.001     # spikes: per sample and joint
    spike_amplitude_sigma: 20.0  # spikes: size in sigmas
    coloured_cutoff_hz: 5.0      # Hz, coloured: corner of the noise's first-order low-pass
    seed: 0
    initial_position: [0.0, 0.0]   # rad: both links horizontal
    initial_velocity: [0.0, 0.0]   # rad/s

observer:
  ros__parameters:
    estimator: observer          # observer | filtered_diff | kalman | levant | full_order | model_kf
    gains: [20.0, 30.0]          # 1/s: K of the observer, or a of the filter (paper: both 20, 30)
    # observer, full_order: explicit = eq. (5) as printed, implicit = the friction by backward
    #   Euler (stable on a stiff light wrist), auto = explicit where max Delta lambda(H^-1 f')
    #   <= 1 over the joint range (the PUMA: 0.03), implicit otherwise
    friction_step: auto
    # The other estimators' gains, one per joint or one for all (each its own unit):
    # rad^2/s^5: spectral density S of the white jerk (process noise). 1 is for estimation
    #   (replay): in the live loop kalman lags at it, and the gains above need S >= 50
    kalman_gains: [1.0]
    kalman_steady_state: false   # true: fixed steady-state gain (discrete Riccati at sample_period)
    # rad/s^3: Lipschitz constant L of the acceleration. 20 replays the sample bags within
    #   1.5x of the best L and suits the gains below; the paper's loop needs 600 (paper.yaml)
    levant_gains: [20.0]
    full_order_gains: [5.0]      # 1/s: bandwidth w of Nicosia-Tomei (L_D = 2 w, k_P = H w^2)
    # model_kf_gains: N^2 m^2/s, spectral density S of model_kf's disturbance torque, per joint
    #   (a joint of small inertia, a wrist, wants its own). Unset = 2 rms^2 / T from the
    #   model's identification residual torque_residual_rms, else from 1 N m RMS.
    model_kf_correlation_time: 1.0  # s: T of model_kf's Gauss-Markov disturbance torque
    model_kf_dynamics: true      # false: model_kf without the model (= the kalman filter)
    max_gap: 0.05                # s: a longer gap or backward jump restarts the estimator
    effort_source: command       # command (the command topic) | joint_states (its effort field)

controller:
  ros__parameters:
    # estimate: a step on each estimate as it arrives (the timer, at control_rate, only while
    #   none comes: holds, stale inputs); timer: every 1/control_rate s. On estimates the
    #   elbow tracks twice as close live (docs/performance.md "Control on each estimate");
    #   a lockstep run steps on its clock's ticks, at control_rate, either way
    control_trigger: estimate
    # false: eq. (6) as the paper, on the latest measurement. true: at the middle of each
    # command's hold (half a control period ahead), the measurement extrapolated to then by
    # the velocity estimate (README "Hold compensation")
    hold_compensation: false
    # true: subtract the estimator's model error torque d^ (model_kf publishes it in the
    # effort field of joint_states_estimated), capped at max_disturbance (default 0.2 x the
    # effort limit); the other estimators have none (README "Disturbance feed-forward")
    disturbance_feedforward: false
    # the live gains: the paper's elbow K_p 500, K_d 48 (config/paper.yaml) leave that loop 9 ms
    # of delay margin with filtered differentiation (the controller's own fallback) and 25 ms
    # with the observer; these leave 50 and 79 ms (benchmarks/loop_margin.py)
    kp: [100.0, 120.0]           # N m/rad
    kd: [55.0, 18.0]             # N m s/rad
    goal_position: [1.0, 1.5]    # rad: the end of the rest-to-rest quintic move
    # ~/joint_trajectory goals: a goal for some of the joints only is refused unless true
    allow_partial_joints_goal: false
    goal_effort_share: 0.8       # of the URDF effort limits a goal's path may need
    move_start: 1.0              # s after the first estimate
    move_duration: 3.0           # s
    trajectory: quintic          # quintic | excitation (identification: Fourier series below)
    excitation_base_frequency: 0.2  # Hz: the series' period is 1 / f = 5 s
    excitation_harmonics: 5      # harmonics 1 .. 5 of f (up to 1 Hz)
    excitation_amplitude: [0.5]  # rad: each joint's peak before scaling into the limits
    excitation_seed: 0           # seed of the random Fourier coefficients
    # excitation_coefficients: rad, the series itself instead of the seed: per joint a_1..a_L
    #   then b_1..b_L, joint after joint (unset: random from the seed)
    excitation_blend: 2.0        # s: blended in from rest at the start position
    excitation_limit_share: 0.8  # of the URDF velocity and effort limits (feed-forward)

run_experiment:
  ros__parameters:
    # Hz: the offline plant at half the live sim arm's rate (still a common multiple of 150 and
    # 250): every paper metric within 5e-11 of the 1500 Hz run (benchmarks/experiment_speed.py),
    # and a run takes about two thirds of the time
    physics_rate: 750.0
    # s: between two events (sample, command) the effort is held, so the plant takes one RK4
    # step of up to 4 ms there (the 750 Hz grid's 1-3 periods) instead of one per period:
    # 7 steps per 20 ms instead of 15, every paper metric within the seed spread
    # (benchmarks/experiment_speed.py); 0: one step per physics period
    max_physics_step: 0.004
    duration: 11.0               # s, the paper's run length
    seeds: 10
