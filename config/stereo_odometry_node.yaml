# Parameters of stereo_odometry_node with their defaults (description; range; read-only = start-up only).
# Regenerate: python -m mvg_ros.ros.configs
/**/stereo_odometry_node:
  ros__parameters:
    # --- StereoIOParams
    # size of the synchroniser queue per input (messages); range [1, 1000] step 1; read-only (set at start-up only)
    queue_size: 5
    # match inputs by approximate stamps instead of exact stamps; read-only (set at start-up only)
    approximate_sync: false
    # approximate sync: largest stamp spread within a set (s); 0 = no limit; range [0.0, 10.0]; read-only (set at start-up only)
    approximate_sync_tolerance_seconds: 0.0
    # subscribe inputs only while an output has a subscriber (stereo_image_proc behaviour); read-only (set at start-up only)
    lazy_subscription: false
    # inputs are raw: undistort and rectify them with the camera_info D, R, P before use (false: images are already rectified, D and R are ignored as in stereo_image_proc); read-only (set at start-up only)
    rectify: false
    # stereo_image_proc's switch: inputs with the system default QoS instead of sensor-data QoS (overrides the input_qos_* parameters); read-only (set at start-up only)
    use_system_default_qos: false
    # input QoS reliability: best_effort (sensor data) or reliable; read-only (set at start-up only)
    input_qos_reliability: best_effort
    # input QoS history: keep_last or keep_all; read-only (set at start-up only)
    input_qos_history: keep_last
    # input QoS depth (messages); range [1, 1000] step 1; read-only (set at start-up only)
    input_qos_depth: 5
    # output QoS reliability: reliable or best_effort; read-only (set at start-up only)
    output_qos_reliability: reliable
    # output QoS history: keep_last or keep_all; read-only (set at start-up only)
    output_qos_history: keep_last
    # output QoS depth (messages); range [1, 1000] step 1; read-only (set at start-up only)
    output_qos_depth: 10
    # warn in diagnostics when no input set has synchronised for this long (s, node clock); range [0.5, 3600.0]; read-only (set at start-up only)
    sync_warn_after_s: 5.0
    # --- FeatureParams
    # corner detector: gftt (Shi-Tomasi), fast or orb
    detector: gftt
    # features kept over the image (tracked + new), spread over the grid; range [20, 10000] step 1
    max_features: 600
    # columns of the detection grid (each cell keeps its share); range [1, 64] step 1
    grid_cols: 12
    # rows of the detection grid; range [1, 64] step 1
    grid_rows: 4
    # smallest distance between two features (px); range [1, 100] step 1
    min_distance_px: 10
    # gftt: corners weaker than this fraction of the strongest are dropped; range [1.0e-05, 0.5]
    gftt_quality: 0.001
    # fast / orb: FAST intensity threshold (grey levels); range [1, 255] step 1
    fast_threshold: 12
    # no features closer than this to the image border (px); range [0, 200] step 1
    border_px: 12
    # Lucas-Kanade window side (px, odd); range [5, 61] step 2
    klt_window_px: 11
    # Lucas-Kanade pyramid levels above the full image for temporal tracking; range [0, 6] step 1
    klt_levels: 3
    # Lucas-Kanade iterations per level; range [1, 200] step 1
    klt_iterations: 30
    # Lucas-Kanade stops when a step is below this (px); range [1.0e-05, 1.0]
    klt_epsilon_px: 0.01
    # forward-backward check: largest distance of a track tracked back to its start (px); range [0.01, 20.0]
    fb_max_px: 0.5
    # Lucas-Kanade pyramid levels for the left-right search of a feature without a disparity guess (new features; larger reaches larger disparities); range [0, 6] step 1
    stereo_levels: 3
    # Lucas-Kanade pyramid levels for the left-right search of a feature with a disparity guess (tracked features: the motion model predicts their disparity); range [0, 6] step 1
    stereo_levels_guided: 1
    # stereo: largest row difference of a match in the rectified pair (px); range [0.05, 20.0]
    stereo_max_dy_px: 1.0
    # stereo left-right check: largest distance of the right match tracked back to the left feature (px); range [0.01, 20.0]
    lr_max_px: 0.5
    # stereo: smallest disparity kept (px, after the principal-point shift); sets the far limit; range [0.0, 1000.0]
    min_disparity_px: 0.5
    # stereo: largest disparity kept (px); sets the near limit; range [1.0, 5000.0]
    max_disparity_px: 300.0
    # at each keyframe, align every feature (affine, gain and bias free) with its patch where it was detected and measure the motion again: frame-to-frame KLT drifts on patches that grow or turn
    keyframe_alignment: true
    # keyframe alignment: Gauss-Newton iterations at most; range [1, 100] step 1
    alignment_iterations: 10
    # keyframe alignment: smallest normalised cross-correlation with the first patch; below it the tracked position is kept; range [-1.0, 1.0]
    alignment_min_zncc: 0.8
    # keyframe alignment: largest move from the tracked position (px); beyond it the tracked position is kept; range [0.01, 50.0]
    alignment_max_shift_px: 2.0
    # --- OdometryParams
    # triangulated points nearer than this are not used (m); range [0.0, 1000.0]
    min_depth_m: 0.1
    # PnP RANSAC inlier threshold (px); range [0.1, 50.0]
    pnp_threshold_px: 2.0
    # PnP RANSAC iterations; range [10, 10000] step 1
    pnp_iterations: 200
    # stereo refinement: Huber threshold on the stereo reprojection error (px); range [0.05, 50.0]
    refine_huber_px: 1.0
    # stereo refinement: a feature whose worst residual exceeds this is an outlier (px); range [0.1, 50.0]
    refine_inlier_px: 2.0
    # stereo refinement: Gauss-Newton iterations; range [1, 100] step 1
    refine_iterations: 10
    # essential matrix solver: usac_accurate, usac_default, usac_magsac, ransac or lmeds
    essential_method: usac_accurate
    # essential-matrix RANSAC threshold (px); range [0.01, 20.0]
    essential_threshold_px: 0.5
    # essential matrix only when the median feature motion since the previous frame is at least this (px): without parallax the translation direction is undefined; range [0.0, 100.0]
    essential_min_parallax_px: 1.0
    # reject the frame when the rotations of the essential-matrix and PnP motions differ by more than this (deg); range [0.01, 180.0]
    max_essential_pnp_deg: 1.0
    # estimate a constant disparity offset of the rig online (a slightly mis-rectified pair, e.g. a right camera yawed by a few hundredths of a degree) and correct the depths with it
    estimate_disparity_offset: true
    # how the disparity offset varies over the image: 'yaw' (a right camera turned about its vertical axis: the offset grows by (1 + ((u - cx) / fx)^2) towards the image sides), 'constant' (a principal point error: the same everywhere) or 'both' (the two estimated together)
    disparity_offset_model: constant
    # prior standard deviation of the disparity offset (px); range [0.001, 100.0]
    disparity_offset_prior_px: 0.5
    # one frame counts at most as a measurement of the offset with this standard deviation (px): frames share features, their errors are not independent; range [0.001, 100.0]
    disparity_offset_frame_sigma_px: 0.1
    # the fused offset never becomes more certain than this (px), so it can follow a slow change; range [0.0001, 100.0]
    disparity_offset_min_sigma_px: 0.02
    # the offset estimate corrects the depths only while it is larger than this (px): smaller values are within the estimator's own scene-dependent bias (up to 0.11 px measured on synthetic corridors whose rig is exact); range [0.0, 100.0]
    disparity_offset_dead_zone_px: 0.15
    # the offset is estimated only from motions at least this much along the optical axis (share of the translation): sideways past a wall the offset and the scale are confounded (measured: a synthetic camera sliding along a corridor wall drifted the estimate to -0.3 px); range [0.0, 1.0]
    disparity_offset_min_forward: 0.7
    # largest disparity offset the estimate may reach (px); range [0.0, 100.0]
    disparity_offset_limit_px: 3.0
    # motion inliers needed for the OK state (fewer: FEW_FEATURES); range [3, 10000] step 1
    min_inliers_ok: 40
    # fewer motion inliers than this: LOST, the frontend re-initialises; range [3, 10000] step 1
    min_inliers_lost: 12
    # frames in RECOVERING after a re-initialisation; range [0, 1000] step 1
    recover_frames: 5
    # new keyframe when fewer than this share of the keyframe features are still tracked; range [0.0, 1.0]
    keyframe_min_tracked_ratio: 0.6
    # new keyframe when the median feature motion since the keyframe exceeds this (px); range [0.0, 10000.0]
    keyframe_parallax_px: 60.0
    # new keyframe after this distance travelled since the keyframe (m); range [0.0, 1000000.0]
    keyframe_max_distance_m: 3.0
    # new keyframe after this rotation since the keyframe (deg); range [0.0, 360.0]
    keyframe_max_rotation_deg: 5.0
    # new keyframe at least this often (s); range [0.0, 1000000.0]
    keyframe_max_interval_s: 1.0
    # smallest pixel noise assumed for the motion covariance (px); range [0.01, 10.0]
    pixel_sigma_px: 0.5
    # a metric motion whose translation standard deviation exceeds this plus max_motion_sigma_ratio times the step since the keyframe is degenerate (features on edges only): the motion model is used (m); the step is the motion model's prediction, or the measured step while no velocity is known yet (start-up, after a long gap); range [0.0, 100.0]
    max_motion_sigma_m: 0.005
    # see max_motion_sigma_m (share of the step since the keyframe); range [0.0, 10.0]
    max_motion_sigma_ratio: 0.02
    # standard deviation of a motion taken from the constant-velocity model (LOST or rejected frames), per frame (m); range [0.0, 1000.0]
    motion_model_sigma_m: 0.5
    # the same for rotation, per frame (rad); range [0.0, 10.0]
    motion_model_sigma_rad: 0.05
    # motion covariance multiplier while FEW_FEATURES or RECOVERING; range [1.0, 1000000.0]
    degraded_covariance_factor: 10.0
    # the motion model predicts at most over this gap between frames (s); longer: no motion assumed; range [0.0, 1000000.0]
    max_prediction_gap_s: 1.0
    # --- OdometryNodeParams
    # frame_id of odom, path, keyframes (the fixed frame, REP-105); read-only (set at start-up only)
    odom_frame: odom
    # child_frame_id of odom: the body frame (REP-105); read-only (set at start-up only)
    base_frame: base_link
    # publish odom -> base_frame on /tf at every frame and the rig (base_frame -> the left optical frame -> the right one, frame ids from the camera_info headers) on /tf_static (needs tf2_msgs: without it, a log line and the tf diagnostics value say so); read-only (set at start-up only)
    publish_tf: true
    # left camera position in base_link, x (m); range [-100.0, 100.0]; read-only (set at start-up only)
    camera_x_m: 0.0
    # left camera position in base_link, y (m); range [-100.0, 100.0]; read-only (set at start-up only)
    camera_y_m: 0.0
    # left camera position in base_link, z (m); range [-100.0, 100.0]; read-only (set at start-up only)
    camera_z_m: 0.0
    # left camera orientation in base_link: roll about x of a body-aligned camera frame (x forward, y left, z up) before the optical axes (z forward, x right, y down) are applied (deg); range [-180.0, 180.0]; read-only (set at start-up only)
    camera_roll_deg: 0.0
    # the same, pitch about y (deg; positive looks down); range [-90.0, 90.0]; read-only (set at start-up only)
    camera_pitch_deg: 0.0
    # the same, yaw about z (deg; positive looks left); range [-180.0, 180.0]; read-only (set at start-up only)
    camera_yaw_deg: 0.0
    # poses kept in path, keyframes and path_optimized (oldest dropped); while path is subscribed, each frame republishes it whole: serialising it cost 3.6 ms at 1000 poses and 36-60 ms at 10000 (bench odometry); range [1, 1000000] step 1; read-only (set at start-up only)
    path_max_poses: 1000
    # windowed bundle adjustment: 'gtsam' (smart stereo factors, fixed-lag smoother; publishes odom_optimized, path_optimized) or 'none'; read-only (set at start-up only)
    backend: gtsam
    # run the backend in a child process so a running update never delays odom (live use); false: inline and deterministic (mvg-ros run sets false); read-only (set at start-up only)
    backend_async: true
    # rig self-check: median over this many frames; range [1, 10000] step 1
    rig_window_frames: 30
    # rig self-check: WARN when the median row offset of left-right matches exceeds this (px); range [0.0, 100.0]
    rig_max_vertical_offset_px: 0.5
    # rig self-check: WARN when the right camera is pitched / rolled against the left by more than this (deg); range [0.0, 90.0]
    rig_max_rotation_deg: 0.1
    # rig self-check: WARN when more than this share of matches has a negative disparity; range [0.0, 1.0]
    rig_max_negative_disparity_share: 0.05
    # rig self-check: WARN when the estimated disparity offset exceeds this (px; a yawed right camera or a wrong principal point); range [0.0, 100.0]
    rig_max_disparity_offset_px: 1.0
    # --- BackendParams
    gtsam:
      # Keyframes kept in the fixed-lag window; older poses are marginalised (keyframes); range [2, 200] step 1
      window_keyframes: 25
      # Fixed-lag smoother: 'incremental' (iSAM2, IncrementalFixedLagSmoother) or 'batch' (Levenberg-Marquardt, BatchFixedLagSmoother)
      smoother: incremental
      # Most extra iSAM2 updates per keyframe (one Gauss-Newton step each), made only while a pose step exceeds relinearize_threshold (count; the batch smoother iterates to convergence); range [0, 10] step 1
      extra_iterations: 2
      # iSAM2 relinearisation threshold on a pose update (tangent units: rad and m); range [0.0, 1.0]
      relinearize_threshold: 0.01
      # Smart factor of a landmark seen by the pose leaving the window: 'marginalize' (marginalised with the pose, its information kept; the track restarts from its next observation) or 'drop' (Kimera-VIO: rebuilt without that observation, which is lost)
      leaving_observations: marginalize
      # Vision factors: 'landmarks' (a GenericStereoFactor3D per observation on an explicit landmark, full (u_left, u_right, v) covariance, LandmarkStereoBackend) or 'smart' (SmartStereoProjectionPoseFactor per track, isotropic noise, SmartStereoBackend)
      factors: landmarks
      # 'landmarks': noise of a feature's position along its track, on u and v (pixels); range [0.001, 100.0]
      track_sigma_px: 0.15
      # 'landmarks': noise of a stereo match's disparity u_left - u_right (pixels); u_left and u_right share the track noise, so they are correlated; range [0.001, 100.0]
      disparity_sigma_px: 0.05
      # 'landmarks': Huber threshold on an observation's whitened residual (sigmas; 0 = Gaussian); range [0.0, 100.0]
      observation_huber_k: 1.345
      # 'landmarks': a landmark's observations are used while its disparity stays within this factor of its first one (dimensionless); the feature's patch grows or shrinks with it and its alignment error with it (measured on synthetic streets: 0.15 px below 1.1, 0.5-0.65 px at 1.2-1.5); range [1.0, 100.0]
      max_track_scale_change: 1.25
      # Stereo measurement noise, isotropic on (u_left, u_right, v) (pixels); range [0.01, 100.0]
      pixel_sigma_px: 1.0
      # Observations inside the window a landmark needs before its factor enters the graph (keyframes); range [2, 200] step 1
      min_track_observations: 2
      # Smart factor linearisation: HESSIAN or JACOBIAN_SVD (GTSAM's IMPLICIT_SCHUR and JACOBIAN_Q are refused: the stereo smart factor does not implement them)
      linearization_mode: HESSIAN
      # Degenerate, outlier or far landmarks: ZERO_ON_DEGENERACY (they add nothing), IGNORE_DEGENERACY or HANDLE_INFINITY (GTSAM throws on them: each throw is a counted failure and the landmark is dropped)
      degeneracy_mode: ZERO_ON_DEGENERACY
      # Landmarks triangulated farther than this from their first camera add nothing (metres; 0 = no limit); range [0.0, 1000000.0]
      landmark_distance_threshold_m: 0.0
      # A landmark whose triangulated point reprojects farther than this from one of its measurements is an outlier and adds nothing (pixels; 0 = off); range [0.0, 1000.0]
      dynamic_outlier_threshold_px: 8.0
      # Re-triangulate a landmark when one of its camera poses moved more than this since the last triangulation (Pose3 tolerance: rotation-matrix entries and metres); range [0.0, 1.0]
      retriangulation_threshold: 0.001
      # Triangulation rank tolerance: a smaller singular value of the DLT system makes the landmark degenerate (pixels); range [0.0, 100.0]
      rank_tolerance: 1.0
      # Noise of the frontend's motion: 'frontend' (its motion_covariance times between_covariance_scale) or 'fixed' (the two sigmas below)
      between_noise: frontend
      # Factor on the frontend's motion covariance (variance scale, dimensionless); range [1.0e-06, 1000000.0]
      between_covariance_scale: 1.0
      # Rotation sigma with 'fixed' noise, also the fallback when a keyframe's covariance is not positive definite (rad); range [1.0e-09, 10.0]
      between_rotation_sigma_rad: 0.005
      # Translation sigma with 'fixed' noise and its fallback (metres); range [1.0e-09, 100.0]
      between_translation_sigma_m: 0.05
      # Huber threshold of the between factor on the whitened residual (sigmas; 0 = Gaussian); range [0.0, 100.0]
      between_huber_k: 3.0
      # Sigma of the prior anchoring the first pose of a segment (rad); range [1.0e-09, 10.0]
      prior_rotation_sigma_rad: 0.0001
      # Sigma of the prior anchoring the first pose of a segment (metres); range [1.0e-09, 100.0]
      prior_translation_sigma_m: 0.0001
      # Sigma of the weak prior put on a pose after a failed update (rad); range [1.0e-06, 100.0]
      stabilise_rotation_sigma_rad: 0.1
      # Sigma of the weak prior put on a pose after a failed update (metres); range [1.0e-06, 1000.0]
      stabilise_translation_sigma_m: 1.0
      # Rebuild-and-retry attempts after a failed update before the keyframe keeps its initial guess and a new segment starts (count); range [0, 10] step 1
      max_retries: 2
      # Compute the newest pose's 6x6 marginal covariance at every keyframe (batch smoother: a full Marginals pass) (on/off)
      compute_covariance: true
