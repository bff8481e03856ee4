# hifihead workflow configuration (schema: data_schema/config.schema.json).
# Paths are relative to the folder snakemake runs in (the repository root).

# Every artefact of a capture goes under RESULTS/<capture name>/<stage>/.
results: results

# The command the rules run for the hifihead CLI. Empty: the `hifihead` beside the Python that
# runs Snakemake, by absolute path, so cluster jobs find it without an activated shell (the
# rules' conda environment's under --sdm conda). Set it where the nodes see the CLI elsewhere.
hifihead_cli: ""

model:
  # ICT-FaceKit source: a checkout, its FaceXModel/ folder or an archive. "auto" looks at
  # $HIFIHEAD_ICT_FACEKIT, ../shared/data/ict-facekit/, then data/downloads/ (./run.sh setup
  # downloads the tested revision there).
  ict_source: auto
  # Where the imported model package is written.
  package: models/ict

# The embedded demo: one synthetic population head rendered as an iPhone TrueDepth capture
# (a Record3D .r3d in landscape, as the phone stores it), with its ground truth beside it.
demo:
  folder: data/demo
  seed: 7
  resolution: 1024   # albedo / normal map size of the demo head
  frames: 240
  hair: short        # scalp hair grown on the demo head ('synth capture --hair'): none, bald, short, long_wavy, ...

# The global PCA albedo model of fit-init and optimize (`hifihead model build-albedo`), built
# from a synthetic population of its own (n_heads maps -> n_heads - 1 modes). Held-out
# reconstruction of 30 unseen population maps at 512 px (scripts/eval_albedo_size.py):
# 25 heads 3.06/255 sRGB RMSE, 50 heads 2.74, 100 heads 2.48, 200 heads (the paper's) 2.36;
# 50 heads take ~32 s to generate (two shards in parallel) and keep fit-init's albedo fit
# small (see README: Fitting evaluation).
# The seed must differ from demo.seed, build_3dmm.seed and the evaluation heads' (1000).
albedo:
  population: data/albedo-population
  n_heads: 50
  shard_size: 25      # heads per population job
  seed: 1
  resolution: 512
  out: models/albedo

# Regional pyramid bases and regional-fit (`hifihead model build-texture-bases`,
# `hifihead regional-fit`): a synthetic population of its own (n_heads maps; per region
# min(components, n_heads - 1) modes). The paper (and the CLIs' defaults) use 200 heads at
# 2048 px hi / 512 lo; that population takes ~15 min to generate and the build ~30 min on
# 2 cores, the package ~1.6 GB at 32 modes. The demo settings below keep the workflow's
# extra time to a few minutes: 40 heads at 1024 hi / 256 lo (the demo head's own maps are
# 1024 px). For real captures set hi: 2048, lo: 512 (and n_heads: 200).
# The seed must differ from demo.seed, albedo.seed, build_3dmm.seed and the evaluation heads'.
texture:
  population: data/texture-population
  n_heads: 40
  shard_size: 20      # heads per population job
  seed: 3
  hi: 1024            # output maps (albedo_2048 / normal_2048 keep their names; the JSON says the size)
  lo: 256             # fitting resolution (the de-lit unwrap)
  components: 32      # modes kept per region
  out: models/texture

# optimize: the multiview RGB-D optimisation (hifihead optimize). `model` is the shape basis
# (the ICT package, or build_3dmm.out once built); every other key is a setting of
# hifihead/fitting/settings.py (defaults shown; any may be left out). Units of the weights:
# linear RGB, mm^2 of depth, px^2 of a 300-px crop, coefficients in std.
optimize:
  model: models/combined   # shape basis of fit-init and optimize (build_3dmm.combined; or models/ict)
  geometry_first:          # Gauss-Newton geometry first, then albedo + light solved and polished by Adam
    enabled: true          # false: the joint Adam loop of `iterations` steps (slower)
    iterations: 20         # Adam steps of the polish
    facial_hair: true      # also for captures with facial hair (false: they take the joint loop)
    worker: true           # the geometry in a second process beside torch's import (false: one process)
  iterations: 150          # joint Adam steps (geometry_first.enabled false)
  lr: 0.05                 # Adam, x lr_decay every lr_decay_every steps (paper)
  crop_size: 300
  weights: {rgb: 20.0, depth: 3.0, identity: 0.5, landmarks: 0.02, shape_reg: 0.001, albedo_reg: 0.001}
  depth_clip_mm2: {default: 16.0, up: 4.0}   # truncation of the squared depth error (reference code)
  depth_norm: l1           # l1: robust |dz| truncated at sqrt(clip); l2: the paper's squared error
  depth_mask_grow: 0.04    # depth loss over the face oval dilated by this x crop size (reaches the jaw)
  identity_every: 30       # identity-network gradient refreshed every k steps, reused between
  refine:                  # after Adam: robust Gauss-Newton of identity + rigid to the fused depth
    iterations: 10         # 0 switches it off
    coarse_iterations: 3   # steps before those on every coarse_stride-th depth sample (cheaper; 0: off)
    coarse_stride: 4
    feature_weight: 3.0    # nose, mouth and eye regions count this much
    terrace_blur: true     # terraced (Portrait) depth: its blur and terraces forward-modelled (false: off)
    hair_bound_mm: 15.0    # within this of facial hair the depth only bounds the skin from outside (0: off)
  vertex_refine:           # last: per-vertex offset of the face toward the fused depth (beyond the basis)
    enabled: true          # false (or hifihead optimize --no-vertex-refine) keeps the basis shape
    smooth: 15.0           # thin-plate weight of the offset (h in mm)
    ridge: 0.3             # weight of |h|^2: holds the offset where the depth says little
    reverse_weight: 0.0    # vertex -> depth pairs beside depth -> vertex (0: off: they pulled the walls
                           # no view sees, lip seam and nostrils, onto the depth)
    max_distance_mm: 1.5   # pairs farther apart do not count
    move_views: true       # a rigid correction of every view but the front, solved with the offset
    filter_blur: true      # the blur of select-frames' depth filter (views.json depth_blur_px) forward-modelled
    prior_noise_mm: 0.3    # smooth and ridge were tuned at this depth noise; cleaner (fused) depth
                           # scales both by (the views' median estimated noise / this)^2 (<= 1); 0: off
  expressions: []          # e.g. [jawOpen, mouthSmile_L, mouthSmile_R] (the output stays neutral)
  depth_noise_reference_mm: 0.4   # views noisier than this (estimated from their depth) count reference / sigma
  facial_hair: true        # beard/moustache pixels left out of the depth and RGB losses
  single_view: {prior: 40.0, landmarks: 0.3, identity: 2.0, identity_every: 10}   # one view (a still)

# complete-head: the head model (`hifihead model build-head`: plain PCA over regions B u C
# of the albedo population's full heads, and the UV-tile templates) and its regression to
# each fitted face (`hifihead complete-head`).
head:
  out: models/head
  template_resolution: 512   # UV tiles 1-6
  seed: 0                    # templates' skin mottling
  ridge: 3.0                 # regression prior (1: a 1 mm residual weighs one std of a mode)
  # reference back head (population mean) on B vs the face on D: the paper's variant is 1;
  # 0 (D alone) is closer to the truth on B and C and creases less (docs/head.md)
  back_weight: 0.0

# build-3dmm (`snakemake build_3dmm`): the source population, the augmented basis and the
# default shape basis of fit-init and optimize (`combined`: ICT's 100 whole-head modes + the
# augmented face directions they lack, `hifihead model combine`; docs/build-3dmm.md). The
# default fit was measured with these sizes (the paper's set is 100,000: ~3x the build time).
# `demo`: the same build at a small size into folders of its own (`snakemake
# combine_basis_demo`), the basis the demo capture fits with (captures.demo.model) so that a
# fresh clone's demo builds in minutes; any other key of the full build may be set there too.
build_3dmm:
  population: data/population
  n_heads: 200
  shard_size: 20      # heads per population job
  seed: 0
  resolution: 64      # albedo / normal maps of the population (build-3dmm uses only the meshes,
                      # identical at any map size)
  n_generated: 30000  # ~18 min wall, 9.5 min CPU at load ~10
  out: models/augmented
  combined: models/combined
  combined_modes: 60  # the largest augmented directions (more let the depth fit reshape the lips)
  demo:               # 100 heads / 10,000: ~6 min wall instead of ~20; fits the mouth no better than ICT
    population: data/population-demo
    n_heads: 100
    n_generated: 10000
    out: models/augmented-demo
    combined: models/combined-demo

# rig: the ARKit blendshapes (hifihead rig). method: how ICT's expression shapes reach the
# completed head: additive (ICT's offsets as they are; seals lids and lips best, docs/rig.md)
# or deformation-transfer.
rig:
  method: additive
# refine-maps (docs/refine.md): the detail networks on the regional fit's maps. They train
# ('snakemake models/refine', cached) on a population of their own, at resolution >= the
# bases' hi resolution. The seed must differ from texture.seed (a head of the bases' own
# population is fitted almost exactly: nothing to learn), demo.seed, albedo.seed,
# build_3dmm.seed and the evaluation heads'.
refine_maps:
  population: data/refine-population
  n_heads: 24
  shard_size: 12
  seed: 11
  resolution: 1024    # maps of the population (the demo's bases are 256 / 1024)
  networks: models/refine
  budget_s: 900       # wall-clock cap of the training (the demo's short training; ~200 steps at load 25)
  steps: 200          # training steps: a reproducible length (null: the budget alone decides)
  calibration_heads: 48   # heads the per-region detail calibration is learnt from (~4 s each at 1024)
  tile: 544           # inference tiles (texels) and their overlap
  overlap: 32
  device: auto        # auto | cpu | cuda (auto: CUDA when torch sees a GPU)
# hair (rules/hair.smk): the style library ('hifihead model build-hair') and the per-capture
# hair ('hifihead hair', from the views and the rig; the export puts it into head.glb).
hair:
  library: models/hair   # the library package
  resolution: 512        # texture size of each style and of hair_albedo.png
  seed: 0                # strand streaks of the textures

# Captures to process: name -> input files and how to read them.
captures:
  demo:
    source: data/demo/demo.r3d
    format: auto      # auto | record3d | portrait | hifi3dface-folder | rgbd-folder
    rotate: auto      # auto | 0 | 90 | 180 | 270 (degrees clockwise that turn frames upright)
    truth: data/demo/truth   # optional: ground truth of a simulated capture (scored in results/demo/score)
    model: models/combined-demo   # optional: the capture's shape basis (default optimize.model): the demo's small build

# select-frames: the paper's two-stage frame selection (schema: data_schema/config.schema.json).
# Angles in degrees (yaw > 0: the subject turns to their left; pitch > 0: chin up), lengths in
# metres. These are the code's defaults (hifihead/frames/settings.py); any key may be left out.
select_frames:
  # pose groups: centre pose and the window a frame's rough pose must lie in; more (finer)
  # groups may be added, "front" is required
  groups:
    front: {yaw: 0.0, pitch: 0.0, yaw_range: [-10.0, 10.0], pitch_range: [-10.0, 10.0]}
    left: {yaw: 30.0, pitch: 0.0, yaw_range: [15.0, 50.0], pitch_range: [-12.0, 12.0]}
    right: {yaw: -30.0, pitch: 0.0, yaw_range: [-50.0, -15.0], pitch_range: [-12.0, 12.0]}
    up: {yaw: 0.0, pitch: 18.0, yaw_range: [-12.0, 12.0], pitch_range: [8.0, 40.0]}
  screening:
    max_abs_yaw: 70.0
    max_abs_pitch: 50.0
    max_abs_roll: 35.0
    max_reprojection: 0.08         # median PnP residual / face size
    eye_open_min: 0.15             # lid gap / eye width of the nearer eye
    eye_open_relative: 0.85        # video: ... and at least this times that of similar poses
    eye_reference_deg: 10.0        # video: "similar": within this many degrees (yaw, pitch)
    mouth_open_max: 0.18           # inner-lip gap / mouth width
    face_size_range: [0.5, 2.0]    # video: landmark box area / the capture's median
    keep_per_group: 20             # frames nearest each group's centre (paper: 10-30)
    window_margin_deg: 5.0         # video: frames must be this far inside a window
    stills_front_slack_deg: 5.0    # stills: the front still may be this far outside its window
  depth:
    range_m: [0.2, 1.0]            # paper 0.4-1, its code 0.1-1; real portraits sit at 0.30-0.39
    bilateral_diameter: 5
    bilateral_sigma_m: 0.01
    bilateral_sigma_px: 2.0
    edge_jump_m: 0.02              # flying-pixel removal
    fill_radius_px: 3              # only holes enclosed within this radius are filled
    fill_max_spread_m: 0.01
  selection:
    blur_sigma_px: 1.0             # LoG on the face crop resampled to blur_crop_px wide
    blur_crop_px: 192
    blur_relative_min: 0.6         # video: sharpness below this times the group median = blurred
    sharpness_tolerance: 0.1       # within 10 % of the sharpest: the one nearest the centre wins
    ransac_iterations: 200
    ransac_sample: 4
    ransac_threshold_m: 0.006
    min_inliers: 12
    min_inlier_fraction: 0.6
    max_inlier_drop: 0.08          # video: non-rigid also when this far below the group's median
    jaw_relative_max: 1.03         # video: mouth open when chin-to-nose-bridge (3D) > this x group median
    min_landmarks_3d: 15
    refined_window_margin_deg: 2.5 # video: pose via the front frame this far inside the window
    visibility_min_cos: 0.3
    icp: true                      # refine relative poses by ICP on the face's depth
    icp_max_distance_m: 0.004
    seed: 0
  fusion:                          # video: each view's depth fused with its neighbours in time
    frames: 2                      # on either side; 0 = off
    gate_m: 0.0015                 # samples this far from the pixel's median drop out
    icp_max_distance_m: 0.004      # registration of a neighbour onto the view (ICP on the face)
    min_fitness: 0.5               # ... used when this share of face points fits
    max_rmse_m: 0.0015             # ... this closely
    max_motion_deg: 10.0           # ... and the head turned at most this much
    max_motion_m: 0.03             # ... and the face's centre moved at most this far
    max_spread_m: 0.01             # no interpolation across depth edges larger than this
    bilateral: true                # fuse the bilateral-filtered frames (false: unfiltered ones; docs/select-frames.md)
  detector: mediapipe
  tracking: true                   # video: MediaPipe tracks between frames
  workers: 2                       # landmark detection processes
  landmark_stride: 3               # video: landmarks on every 3rd frame first, then around the candidates (1: all)
