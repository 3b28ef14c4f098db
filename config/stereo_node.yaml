# Parameters of stereo_node with their defaults (description; range; read-only = start-up only).
# Regenerate: python -m mvg_ros.ros.configs
/**/stereo_node:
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
    # --- StereoParams
    # Stereo algorithm: Block Matching (0) or Semi-Global Block Matching (1); range [0, 1] step 1
    stereo_algorithm: 0
    # Normalization window size in pixels (must be odd; BM only); range [5, 255] step 2
    prefilter_size: 9
    # Bound on normalized pixel values; range [1, 63] step 1
    prefilter_cap: 31
    # SAD correlation window width in pixels (must be odd); range [5, 255] step 2
    correlation_window_size: 15
    # Disparity to begin search at in pixels; range [-2048, 2048] step 1
    min_disparity: 0
    # Number of disparities to search in pixels (must be a multiple of 16); range [32, 4096] step 16
    disparity_range: 64
    # Filter out if SAD window response does not exceed texture threshold (BM only); range [0, 10000] step 1
    texture_threshold: 10
    # Reject regions smaller than this size in pixels; range [0, 1000] step 1
    speckle_size: 100
    # Maximum allowed difference between detected disparities; range [0, 31] step 1
    speckle_range: 4
    # Maximum allowed difference in the left-right disparity check in pixels (Semi-Global Block Matching only; 0 = off); range [0, 128] step 1
    disp12_max_diff: 0
    # SGBM mode: 0 SGBM (5 paths), 1 HH (8 paths), 2 SGBM_3WAY, 3 HH4 (Semi-Global Block Matching only); range [0, 3] step 1
    sgbm_mode: 0
    # Filter out if best match does not sufficiently exceed the next-best match (percent); range [0.0, 100.0]
    uniqueness_ratio: 15.0
    # Penalty on disparity changes of +-1 between neighbours (Semi-Global Block Matching only); range [0.0, 4000.0]
    P1: 200.0
    # Penalty on disparity changes of more than 1 between neighbours, >= P1 (Semi-Global Block Matching only); range [0.0, 4000.0]
    P2: 400.0
    # Name of the base parameter set: 'compatible' (stereo_image_proc) or 'accuracy'; setting it applies that preset's values to every matcher field
    preset: compatible
    # Also match the leftmost columns, which OpenCV leaves invalid (pads the pair on the left by min_disparity + disparity_range pixels)
    full_width: false
    # Left-right consistency check: also match right->left and drop pixels whose two disparities differ by more than lr_max_diff_px
    lr_check: false
    # Largest left-right disagreement kept by lr_check, pixels; range [0.0, 16.0]
    lr_max_diff_px: 1.0
    # Fill pixels without an estimate along the row with the farther (smaller) of the nearest valid disparities left and right
    fill_holes: false
    # Edge-aware filter: weighted median of the disparity near its edges, weights from the left image grey levels (snaps boundaries to image edges)
    edge_filter: false
    # Edge-aware filter radius in pixels; range [1, 15] step 1
    edge_filter_radius: 4
    # Edge-aware filter grey-level sigma (0-255 scale); range [0.5, 255.0]
    edge_filter_sigma_color: 10.0
    # --- RangeAutoParams
    # Grow disparity_range automatically (multiples of 16, never shrinking) while the dense disparities saturate at the top of the search range; disparity_range is the start value; diagnostics show disparity_range_in_use
    disparity_range_auto: false
    # Largest disparity_range disparity_range_auto grows to (pixels, multiple of 16; also at most the image width); range [32, 4096] step 16
    disparity_range_max: 256
    # --- StereoNodeParams
    # also synchronise left/image_rect_color for the cloud colour (false: colour from left/image_rect); read-only (set at start-up only)
    color_input: false
    # --- CloudParams
    # write 16-byte points (x y z rgb) instead of the padded 32-byte layout
    avoid_point_cloud_padding: false
    # add an rgb field coloured from the left image (false: x y z only)
    use_color: true
