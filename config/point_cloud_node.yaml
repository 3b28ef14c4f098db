# Parameters of point_cloud_node with their defaults (description; range; read-only = start-up only).
# Regenerate: python -m mvg_ros.ros.configs
/**/point_cloud_node:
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
    # --- CloudParams
    # write 16-byte points (x y z rgb) instead of the padded 32-byte layout
    avoid_point_cloud_padding: false
    # add an rgb field coloured from the left image (false: x y z only)
    use_color: true
