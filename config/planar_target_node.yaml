# Parameters of planar_target_node with their defaults (description; range; read-only = start-up only).
# Regenerate: python -m mvg_ros.ros.configs
/**/planar_target_node:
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
    # --- TargetParams
    # the target: chessboard | charuco; read-only (set at start-up only)
    target_type: chessboard
    # inner corners along the board rows (OpenCV pattern width); range [2, 100] step 1; read-only (set at start-up only)
    target_cols: 9
    # inner corners along the board columns (OpenCV pattern height); range [2, 100] step 1; read-only (set at start-up only)
    target_rows: 6
    # side of a square (m); range [0.001, 10.0]; read-only (set at start-up only)
    square_size: 0.1
    # charuco: side of a marker (m), smaller than the square; range [0.0, 10.0]; read-only (set at start-up only)
    marker_size: 0.075
    # charuco: the markers' OpenCV ArUco dictionary; read-only (set at start-up only)
    aruco_dictionary: DICT_5X5_100
    # frame id of the target (the child frame of its TF); read-only (set at start-up only)
    target_frame: target
    # publish left optical frame -> target_frame on /tf (needs tf2_msgs); read-only (set at start-up only)
    publish_tf: true
