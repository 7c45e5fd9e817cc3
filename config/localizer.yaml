# Localizer node parameters (ros2 run anyvisloc_ros localizer --ros-args --params-file config/localizer.yaml).
#
# Relative paths are resolved against the node's CURRENT WORKING DIRECTORY: the defaults expect the
# demo scene generated at demo/scene by `make demo`, run from the repository root.
# Every key is a declared ROS parameter (ros2 param describe /localizer <name>); an unknown key is an
# error.  Keep models.* and gallery.* equal to config/gallery.yaml: the gallery published by the
# gallery node is checked against this node's own map (content hash) and global descriptor (model id).

/**/localizer:
  ros__parameters:
    # ---- node parameters ----
    # Reference map: an AnyVisLoc scene folder or *_reference.json, an ortho GeoTIFF (with
    # dsm_path), or a folder holding ortho.tif + dsm.tif.  A relative path is resolved against the
    # node's current working directory.
    map_path: 'demo/scene'
    # Which map of an AnyVisLoc scene to use. One of: aerial, satellite.
    map_mode: aerial
    # DSM GeoTIFF when map_path is an ortho GeoTIFF ('' otherwise).
    dsm_path: ''
    # Geo anchor override: projected CRS of the map grid, e.g. 'EPSG:32610' ('' = use the map's own
    # anchor, if any).
    anchor.crs: ''
    # Geo anchor override: easting of the map origin (centre of ortho pixel (0, 0)), metres.
    anchor.origin_easting: 0.0
    # Geo anchor override: northing of the map origin, metres.
    anchor.origin_northing: 0.0
    # Geo anchor override: map z + this = height in the CRS's vertical datum, metres.
    anchor.height_offset: 0.0
    # Geoid height N (ellipsoid - geoid) of the area, metres; NaN = unknown.  Used where no geoid
    # grid gives N (see anchor.vertical_datum).  Also applies to the map's own anchor.
    anchor.geoid_undulation: .nan
    # Vertical datum of the map heights: ellipsoidal, egm96 or egm2008 (N from the geoid grid),
    # unknown (N = anchor.geoid_undulation, or 0 with the vertical variance widened to cover the
    # geoid); '' = the map's own declaration (unknown if none).
    anchor.vertical_datum: ''
    # Geoid grid file (PROJ .gtx/.tif) for anchor.vertical_datum ('' = the datum's standard grid,
    # e.g. egm96_15.gtx from proj-data, searched in the PROJ data dirs).
    anchor.geoid_grid: ''
    # Camera input: CompressedImage (jpeg/png) or raw Image. One of: compressed, raw.
    image_transport: compressed
    # Camera topic ('' = /camera/image_raw/compressed for compressed, /camera/image_raw for raw).
    image_topic: ''
    # sensor_msgs/CameraInfo topic.
    camera_info_topic: '/camera/camera_info'
    # sensor_msgs/Imu topic (orientation in true-north ENU, REP-145).
    imu_topic: '/imu/data'
    # Altitude topic: PointStamped (datum) or Range (agl).
    altitude_topic: '/altitude'
    # nav_msgs/Odometry used as position prior (use_position_prior).
    odometry_topic: '/odometry/filtered'
    # Gallery cloud from the gallery node (latched).
    gallery_topic: '/anyvisloc/gallery'
    # Gallery manifest from the gallery node (latched).
    manifest_topic: '/anyvisloc/gallery_manifest'
    # 'datum': PointStamped z = height above the map datum; 'agl': sensor_msgs/Range = height
    # above ground. One of: datum, agl.
    altitude_type: datum
    # Rotation base_link (the Imu frame) -> camera optical frame as ROS roll, pitch, yaw in degrees
    # (default: REP-103 camera_link -> optical, i.e. the Imu reports the camera head's forward-left-
    # up frame).
    camera_mount_rpy_deg: [-90.0, 0.0, -90.0]
    # Take each frame's heading 1-sigma from the Imu's declared orientation covariance (its variance
    # about the up axis), never below imu_heading_sigma_floor_deg; false: localizer.heading_sigma_deg
    # for every frame (independent views, as the dataset samples).
    heading_from_imu: true
    # Floor on the Imu's declared heading 1-sigma: an ordinary magnetometer claims a degree or two
    # and is 5-30 deg off in flight (near motors, after a battery swap, in a city); 0 = trust the
    # Imu's declaration.
    imu_heading_sigma_floor_deg: 15.0
    # Largest stamp difference between an image and the attitude/altitude used for it; beyond it the
    # frame is a NO_FIX (no_attitude / no_altitude).
    sync_tolerance_s: 0.05
    # Attitude and altitude samples kept (ring buffers).
    buffer_length: 400
    # On a NO_FIX publish a NavSatFix with status NO_FIX (-1) and NaN lat/lon/alt (true) or nothing
    # (false).
    publish_no_fix: true
    # Orientation published in ~/pose: the camera optical frame's ('camera') or the body's
    # ('base_link' = camera * mount^-1). One of: camera, base_link.
    pose_frame: base_link
    # frame_id of ~/pose (the ENU map frame).
    map_frame: map
    # frame_id of ~/fix.  The fix is the camera centre; robot_localization's navsat_transform looks
    # this frame up in TF to remove the antenna (here: camera) lever arm, so name the camera frame
    # that TF knows.
    fix_frame_id: camera_optical_frame
    # Publish ~/debug_image with the PnP inliers drawn.
    debug_image: false
    # Narrow retrieval around the EKF position (odometry_topic, frame map_frame).
    use_position_prior: false
    # Odometry older than this (to the image stamp) is not used.
    position_prior_max_age_s: 1.0
    # Frames that waited longer than this before processing are dropped.
    max_latency_s: 2.0
    # Use the tile features of the gallery cache file named in the manifest when it is readable and
    # its key matches.
    use_cached_features: true
    # Period of /diagnostics.
    diagnostics_period_s: 1.0
    # Diagnostics stay WARN this long after a bad input.
    diagnostics_warn_hold_s: 3.0
    # No image for this long: the inputs diagnostics go STALE.
    frame_timeout_s: 3.0
    # Each bad-input reason is logged at most once per this period.
    log_throttle_s: 2.0

    # ---- the config tree (anyvisloc_ros/config.py; the same keys as the CLI tools' YAML) ----
    # Folder holding manifest.json and the ONNX files ('' = $ANYVISLOC_MODELS or <repo>/models).
    models.models_dir: ''
    # onnxruntime execution provider; falls back to cpu with a warning when missing.
    models.provider: cpu
    # onnxruntime intra-op threads (0 = onnxruntime's default).
    models.threads: 0
    # Let onnxruntime's CPU threads busy-wait between runs (off: the matching between the models gets the cores).
    models.spin: false
    # Flush denormal floats to zero in onnxruntime (FTZ/DAZ): the attention softmaxes underflow into them, and x86 computes them many times slower.
    models.flush_denormals: true
    # Global descriptor: a manifest 'global' model name, or 'vlad'.
    gallery.descriptor: effnet_lite0_gem
    # Lowest flight height above ground the tiling must cover.
    gallery.altitude_min_m: 30.0
    # Highest flight height above ground the tiling must cover.
    gallery.altitude_max_m: 300.0
    # Horizontal field of view assumed when sizing tiles.
    gallery.hfov_deg: 70.0
    # Fractional overlap between neighbouring tiles of one level.
    gallery.overlap: 0.5
    # Ratio between successive tile ground sizes.
    gallery.scale_step: 1.4142135623730951
    # Tile image size in pixels for local features (square).
    gallery.tile_px: 512
    # Upper bound on the number of tile sizes.
    gallery.max_levels: 8
    # Extract and cache local features for every tile.
    gallery.cache_local_features: true
    # Gallery cache folder ('' = <scene>/.anyvisloc_cache or the user cache dir).
    gallery.cache_dir: ''
    # Query geometry: 'rectify' (ground-plane homography, ours) or 'baseline' (paper).
    localizer.geometry: rectify
    # rectify: a tile-sized square around the optical axis ('tile') or the whole clipped footprint
    # ('footprint'). One of: tile, footprint.
    localizer.view_extent: tile
    # Attitude prior used: yaw+pitch, pitch only, or none.
    localizer.prior: yp
    # Candidate choice: top1, topn (re-rank by inliers), all, or none (direct search).
    localizer.strategy: topn
    # Candidates matched for 'topn'.
    localizer.top_n: 5
    # rectify + topn: retrieved tiles screened by a cheap 2D-agreement check (MNN on the strongest
    # keypoints); the top_n best-agreeing are matched in full (0 = off: the top_n retrieved are).
    localizer.shortlist: 100
    # Keypoints per image in the shortlist screen.
    localizer.shortlist_keypoints: 256
    # Local features: xfeat, aliked_n16rot, aliked_t16, sift, orb.
    localizer.extractor: xfeat
    # Matcher: mnn, lighterglue (xfeat), lightglue (aliked), ratio (sift), hamming (orb).
    localizer.matcher: mnn
    # Stronger matcher re-run on the best candidates only ('' = none): '', lighterglue, lightglue.
    localizer.refine_matcher: ''
    # Candidates re-matched with refine_matcher.
    localizer.refine_top: 2
    # No refine when the best candidate already has this many PnP inliers (0 = always refine; at 500 it cost sub-metre fixes on the towns, docs/benchmarks.md).
    localizer.refine_skip_inliers: 0
    # Refine with only the keypoints the candidate's pose says are co-visible, each frame widened by this share of its side (0 = all keypoints).
    localizer.refine_covisible_margin: 0.0
    # Solve the refined candidate on its primary inliers and the refine matches together.
    localizer.refine_union: false
    # Keypoints per image.
    localizer.top_k: 2048
    # Longest side of the rectified query.
    localizer.query_max_px: 640
    # Clip the rectified view where the ground resolution is this much worse.
    localizer.max_gsd_degradation: 4.0
    # With a position prior, search tiles within this radius (0 = from its sigma).
    localizer.search_radius_m: 0.0
    # rectify: skip PnP for candidates whose matches agree on no 2D similarity.
    localizer.verify_2d: true
    # A candidate overlapping a better-agreeing posed one gets PnP only above this share of its agreement (0 = always).
    localizer.overlap_solve_ratio: 0.0
    # Minimal solver inside RANSAC.
    localizer.pnp: p3p
    # RANSAC reprojection threshold, raw pixels (paper: 8).
    localizer.ransac_reproj_px: 8.0
    # RANSAC iterations (paper: 2000).
    localizer.ransac_iterations: 2000
    # RANSAC confidence (paper: 0.999).
    localizer.ransac_confidence: 0.999
    # Refit on the inliers: sqpnp, lm or none.
    localizer.refine: sqpnp
    # Inflation of the Jacobian covariance, calibrated by NEES (docs).
    localizer.covariance_scale: 1.0
    # Floor on the horizontal 1-sigma (DSM and map georeferencing error).
    localizer.sigma_floor_m: 0.5
    # Horizontal 1-sigma added in view pixels (matching error scales with the GSD).
    localizer.sigma_gsd_px: 2.5
    # Horizontal 1-sigma added per metre of DSM cell size (a coarse DSM misplaces roof and tree
    # heights; calibrated on a 30 m satellite DSM).
    localizer.sigma_dsm_fraction: 0.2
    # 1-sigma of the IMU's tilt (its gravity direction) as a prior in the chosen pose's refit; 0 =
    # no prior (docs).
    localizer.tilt_prior_sigma_deg: 1.0
    # The inliers weigh as this many independent ones against the tilt prior.
    localizer.tilt_prior_n_eff: 50.0
    # Horizontal 1-sigma added in camera pixels at the inliers' median depth (the image's own
    # ground footprint; calibrated on dev seed 2001, docs).
    localizer.sigma_query_px: 3.0
    # Declared 1-sigma of the attitude prior's heading (e.g. a magnetometer 5-30 deg off); > 0 splits
    # the attitude gate into a tilt check and a heading check that allows for it (0 = one combined
    # gate).
    localizer.heading_sigma_deg: 0.0
    # Prior 'yp': with a heading 1-sigma (heading_sigma_deg, or the prior's own) of at least this, the
    # query is also rectified at heading turns of heading_search_step_deg out to the heading gate's
    # tolerance; the shortlist screen keeps the best heading_search_keep of them (0 = never; docs).
    localizer.heading_search_sigma_deg: 15.0
    # Heading step between searched hypotheses (the matchers hold about +-45 deg of in-plane
    # rotation).
    localizer.heading_search_step_deg: 30.0
    # Searched heading and tilt hypotheses span max_attitude_error_deg plus this many sigmas of
    # the declared uncertainty (never more than gates.prior_sigmas: the search never tries what
    # the gate would refuse).
    localizer.search_sigmas: 2.0
    # Most attitude hypotheses searched in a frame (heading turns crossed with tilts, the
    # nearest kept; one axis alone never needs more than 12).
    localizer.search_max_hypotheses: 16
    # Searched attitude hypotheses (heading and tilt) kept for full matching and PnP.
    localizer.heading_search_keep: 2
    # Declared 1-sigma of the attitude prior's tilt (a gimbal angle that is not reported, a
    # badly levelled AHRS); > 0 splits the attitude gate and lets the tilt check allow for it,
    # weakens the tilt-prior refit to it, and from tilt_search_sigma_deg on searches tilt
    # hypotheses (0 = the tilt is good to a few degrees).
    localizer.tilt_sigma_deg: 0.0
    # With a tilt 1-sigma (tilt_sigma_deg) of at least this, the query is also rectified at
    # tilts tilt_search_step_deg apart out to the tilt check's tolerance, ranked with the
    # heading hypotheses by the shortlist screen (0 = never; docs).
    localizer.tilt_search_sigma_deg: 5.0
    # Tilt step between searched hypotheses (XFeat + MNN found right poses from views rectified
    # 10-25 deg off in tilt, docs).
    localizer.tilt_search_step_deg: 20.0
    # Re-rectify the query with the best candidate's PnP attitude when that is this far from the
    # attitude its view was rectified with, and match its tile again; kept only when the inliers grow
    # (0 = never; 5 measured no change on the dev town, docs).
    localizer.rerectify_deg: 0.0
    # Fewest PnP inliers for a FIX.
    localizer.gates.min_inliers: 35
    # Fewest inliers / matches for a FIX.
    localizer.gates.min_inlier_ratio: 0.1
    # Largest inlier reprojection RMS (raw pixels) for a FIX.
    localizer.gates.max_reproj_rms_px: 5.0
    # Largest angle between PnP and IMU camera attitude.
    localizer.gates.max_attitude_error_deg: 10.0
    # Largest PnP-vs-prior altitude difference (plus 10 % of height).
    localizer.gates.max_altitude_error_m: 15.0
    # Largest speed implied by the jump from the last fix.
    localizer.gates.max_speed_mps: 40.0
    # NO_FIX when a distant runner-up has at least this share of the best inliers.
    localizer.gates.ambiguity_ratio: 0.5
    # Runner-ups closer than this to the best are not ambiguous.
    localizer.gates.ambiguity_distance_m: 20.0
    # Largest 1-sigma horizontal uncertainty for a FIX.
    localizer.gates.max_sigma_m: 15.0
    # Split attitude gate (heading_sigma_deg or tilt_sigma_deg > 0): the heading and the tilt
    # may each differ by max_attitude_error_deg plus this many sigmas of the prior's declared
    # heading or tilt uncertainty.
    localizer.gates.prior_sigmas: 3.0
    # Track the fixes: search near the predicted position (constant velocity, or the odometry prior),
    # globally when the track is lost; estimate the heading bias (the nodes; the offline evaluation
    # of independent samples never tracks).
    localizer.tracking.enabled: true
    # NO_FIX frames in a row after which the track is lost (global search).
    localizer.tracking.max_misses: 5
    # The track is lost when the predicted 1-sigma position error exceeds this.
    localizer.tracking.max_sigma_m: 100.0
    # Fixes in a row, the first from a global search, before a track is 'tracking'.
    localizer.tracking.confirm_fixes: 3
    # A fix further than this many sigmas from the track's prediction (both covariances) loses
    # the track and starts a new one at it: a kidnap is reported as a loss (0 = never).
    localizer.tracking.jump_sigmas: 5.0
    # 1-sigma of the speed before a track has measured it.
    localizer.tracking.speed_sigma_mps: 15.0
    # 1-sigma of the acceleration the constant-velocity model allows.
    localizer.tracking.accel_sigma_mps2: 2.0
    # Estimate the attitude prior's heading bias from the fixes and correct the heading with it.
    localizer.tracking.estimate_heading_bias: true
    # 1-sigma of one fix's heading-bias measurement (PnP yaw minus Imu yaw).
    localizer.tracking.heading_noise_deg: 2.0
    # 1-sigma drift of the heading bias per second.
    localizer.tracking.heading_drift_deg_s: 0.05
    # The tracking status WARNs that the compass needs calibrating when the estimated heading bias
    # is larger than this.
    localizer.tracking.heading_bias_warn_deg: 10.0
