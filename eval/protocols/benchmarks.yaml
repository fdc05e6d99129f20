# Evaluation protocol of every benchmark in the WildPose paper. `wp-eval pose|depth` reads these.
#   dataset:    loader in eval.datasets
#   table:      key of the published numbers in published.yaml (columns follow `sequences`)
#   summary:    [table, column] holding the published average when `table` has none
#   metric:     ate (Sim(3)/SE(3)/none-aligned ATE RMSE) | ate_scale_normalised (Sintel) | depth
#   unit:       m | cm | normalised; ATE is reported in this unit
#   resolution: [H, W] working resolution given to the pipeline as a pixel-area target
#               (aspect ratio kept); informational unless the pipeline reads it from config
#   stride:     use every stride-th frame; frames: [start, end) of the frame list, null = all
#   max_gap:    seconds, timestamp association between prediction and ground truth
# `source` says where a setting comes from; `assumed` marks choices the paper does not state.

wildslam_mocap:
  command: pose
  dataset: wildslam
  table: wildslam_mocap
  runtime_table: runtime
  metric: ate
  alignment: sim3
  unit: cm
  resolution: [384, 512]
  stride: 1
  frames: null
  max_gap: 0.08
  source: "paper Sec. 4.1 (Sim(3) Umeyama ATE), anchors.md (384x512 benchmarks)"
  sequences:
    - {id: ANYmal1, column: ANYmal1}
    - {id: ANYmal2, column: ANYmal2}
    - {id: ball, column: Ball}
    - {id: crowd, column: Crowd}
    - {id: person_tracking, column: Person}
    - {id: racket, column: Racket}
    - {id: stones, column: Stones}
    - {id: table_tracking1, column: Table1}
    - {id: table_tracking2, column: Table2}
    - {id: umbrella, column: Umbrella}

bonn:
  command: pose
  dataset: bonn
  table: bonn
  metric: ate
  alignment: sim3
  unit: cm
  resolution: [384, 512]
  stride: 1
  frames: null
  max_gap: 0.02
  source: "paper Tab. 2; WildGS-SLAM benchmark sequences"
  sequences:
    - {id: rgbd_bonn_balloon, column: Balloon}
    - {id: rgbd_bonn_balloon2, column: Balloon2}
    - {id: rgbd_bonn_crowd, column: Crowd}
    - {id: rgbd_bonn_crowd2, column: Crowd2}
    - {id: rgbd_bonn_person_tracking, column: Person}
    - {id: rgbd_bonn_person_tracking2, column: Person2}
    - {id: rgbd_bonn_moving_nonobstructing_box, column: Moving}
    - {id: rgbd_bonn_moving_nonobstructing_box2, column: Moving2}

tum_dynamic:
  command: pose
  dataset: tum
  table: tum_dynamic
  metric: ate
  alignment: sim3
  unit: cm
  resolution: [384, 512]
  stride: 1
  frames: null
  max_gap: 0.02
  source: "paper Tab. 3"
  sequences:
    - {id: rgbd_dataset_freiburg3_walking_static, column: f3/ws}
    - {id: rgbd_dataset_freiburg3_walking_xyz, column: f3/wx}
    - {id: rgbd_dataset_freiburg3_walking_rpy, column: f3/wr}
    - {id: rgbd_dataset_freiburg3_walking_halfsphere, column: f3/whs}

tum_static:
  command: pose
  dataset: tum
  table: tum_static
  summary: [pose_others, TUM RGB-D static]
  metric: ate
  alignment: sim3
  unit: m
  resolution: [384, 512]
  stride: 1
  frames: null
  max_gap: 0.02
  source: "paper supplement Tab. (tum_static), following MASt3R-SLAM"
  sequences:
    - {id: rgbd_dataset_freiburg1_360, column: "360"}
    - {id: rgbd_dataset_freiburg1_desk, column: desk}
    - {id: rgbd_dataset_freiburg1_desk2, column: desk2}
    - {id: rgbd_dataset_freiburg1_floor, column: floor}
    - {id: rgbd_dataset_freiburg1_plant, column: plant}
    - {id: rgbd_dataset_freiburg1_room, column: room}
    - {id: rgbd_dataset_freiburg1_rpy, column: rpy}
    - {id: rgbd_dataset_freiburg1_teddy, column: teddy}
    - {id: rgbd_dataset_freiburg1_xyz, column: xyz}

7scenes:
  command: pose
  dataset: 7scenes
  table: 7scenes
  summary: [pose_others, 7-Scenes]
  metric: ate
  alignment: sim3
  unit: m
  resolution: [384, 512]
  stride: 1
  frames: null
  max_gap: 0.001
  source: "paper supplement Tab. (7scenes), following MASt3R-SLAM"
  assumed: "one sequence per scene, seq-01 (the paper does not list the sub-sequences)"
  sequences:
    - {id: chess/seq-01, column: chess}
    - {id: fire/seq-01, column: fire}
    - {id: heads/seq-01, column: heads}
    - {id: office/seq-01, column: office}
    - {id: pumpkin/seq-01, column: pumpkin}
    - {id: redkitchen/seq-01, column: kitchen}
    - {id: stairs/seq-01, column: stairs}

sintel:
  command: pose
  dataset: sintel
  table: pose_others
  table_column: Sintel
  metric: ate_scale_normalised
  alignment: sim3
  unit: normalised
  resolution: null
  stride: 1
  frames: null
  max_gap: 0.001
  source: "MegaSaM's Sintel evaluation: 18 sequences, GT divided by the first-to-last camera
    distance, Sim(3)-aligned ATE; the paper reports the average only"
  assumed: "render pass 'final'; working resolution left to the pipeline"
  sequences:
    - {id: alley_1, column: alley_1}
    - {id: alley_2, column: alley_2}
    - {id: temple_2, column: temple_2}
    - {id: temple_3, column: temple_3}
    - {id: market_5, column: market_5}
    - {id: mountain_1, column: mountain_1}
    - {id: bamboo_2, column: bamboo_2}
    - {id: bamboo_1, column: bamboo_1}
    - {id: ambush_4, column: ambush_4}
    - {id: ambush_5, column: ambush_5}
    - {id: ambush_6, column: ambush_6}
    - {id: market_2, column: market_2}
    - {id: market_6, column: market_6}
    - {id: cave_4, column: cave_4}
    - {id: cave_2, column: cave_2}
    - {id: shaman_3, column: shaman_3}
    - {id: sleeping_1, column: sleeping_1}
    - {id: sleeping_2, column: sleeping_2}

scannet:
  command: pose
  dataset: scannet
  table: scannet
  metric: ate
  alignment: sim3
  unit: cm
  resolution: [384, 512]
  stride: 1
  frames: null
  max_gap: 0.001
  source: "paper supplement Tab. (scannet); DROID-SLAM row from GO-SLAM"
  assumed: "all frames of each scene; frames without a valid GT pose are skipped"
  sequences:
    - {id: scene0000_00, column: "0000"}
    - {id: scene0059_00, column: "0059"}
    - {id: scene0106_00, column: "0106"}
    - {id: scene0169_00, column: "0169"}
    - {id: scene0181_00, column: "0181"}
    - {id: scene0207_00, column: "0207"}

bonn_depth:
  command: depth
  dataset: bonn
  table: bonn_depth
  metric: depth
  alignment: median_scale_shift
  min_depth: 0.1
  max_depth: 100.0
  cap: null
  unit: m
  resolution: [384, 512]
  stride: 10
  frames: null
  max_gap: 0.02
  source: "paper Sec. 4.3: all 8 Bonn sequences, temporal stride 10, MegaSaM's pipeline;
    anchors.md: valid 0.1 < gt < 100, one scale and shift per sequence"
  assumed: "MegaSaM-style median alignment in depth space (the paper does not name the mode);
    DepthCrafter-style rows in the paper may have used least squares in disparity"
  sequences:
    - {id: rgbd_bonn_balloon, column: Balloon}
    - {id: rgbd_bonn_balloon2, column: Balloon2}
    - {id: rgbd_bonn_crowd, column: Crowd}
    - {id: rgbd_bonn_crowd2, column: Crowd2}
    - {id: rgbd_bonn_person_tracking, column: Person}
    - {id: rgbd_bonn_person_tracking2, column: Person2}
    - {id: rgbd_bonn_moving_nonobstructing_box, column: Moving}
    - {id: rgbd_bonn_moving_nonobstructing_box2, column: Moving2}

# Not in the paper: the real sequences in shared/data, for smoke-testing the harness.
hololens:
  command: pose
  dataset: deepvideomvs
  table: null
  metric: ate
  alignment: sim3
  unit: m
  resolution: [384, 512]
  stride: 1
  frames: null
  max_gap: 0.001
  source: "project test data (DeepVideoMVS sample)"
  sequences:
    - {id: hololens-000, column: hololens-000}

kitti:
  command: pose
  dataset: kitti
  table: null
  metric: ate
  alignment: sim3
  unit: m
  resolution: [384, 512]
  stride: 1
  frames: null
  max_gap: 0.001
  source: "project test data (KITTI odometry 06, frames 0-50)"
  sequences:
    - {id: kitti-06-first51, column: "06 (0-50)"}

hololens_depth:
  command: depth
  dataset: deepvideomvs
  table: null
  metric: depth
  alignment: median_scale_shift
  min_depth: 0.1
  max_depth: 100.0
  cap: null
  unit: m
  resolution: [384, 512]
  stride: 10
  frames: null
  max_gap: 0.001
  source: "project test data (DeepVideoMVS sample), Bonn depth protocol's settings"
  sequences:
    - {id: hololens-000, column: hololens-000}
