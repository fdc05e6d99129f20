# Published numbers of every results table of the WildPose paper
# (shared/paper/wildpose-cvpr2026.tex), transcribed row by row; `null` = "-" / OOM in the paper.
# Groups: `keyframe` = evaluated on keyframe poses only (easier), `full` = full trajectory.
# tests/test_eval_protocols.py parses the .tex and checks every value below against it.

wildslam_mocap:
  label: tab:mocap_tracking
  title: Tracking Performance on Wild-SLAM MoCap Dataset
  metric: ATE RMSE
  unit: cm
  lower_is_better: true
  columns: [ANYmal1, ANYmal2, Ball, Crowd, Person, Racket, Stones, Table1, Table2, Umbrella, Avg.]
  rows:
    - {method: MASt3R-SLAM, group: keyframe, values: [0.5, 1.2, 0.5, 1.3, 4.5, 1.9, 0.9, 4.2, 29.5, 1.5, 4.59]}
    - {method: VGGT, group: keyframe, values: [1.2, 87.2, 1.0, 1.3, 2.9, 1.7, 2.0, 1.9, 58.8, 1.2, 15.91]}
    - {method: pi3, group: keyframe, values: [0.8, 3.7, 0.9, 1.1, 1.8, 1.5, 1.3, 2.4, 5.7, 1.1, 2.02]}
    - {method: DROID-SLAM, group: full, values: [0.6, 4.7, 1.2, 2.3, 0.6, 1.5, 3.4, 48.0, 95.6, 3.8, 16.17]}
    - {method: WildGS-SLAM, group: full, values: [0.2, 0.3, 0.2, 0.3, 0.8, 0.4, 0.3, 0.6, 1.3, 0.2, 0.46]}
    - {method: MegaSaM, group: full, values: [0.6, 2.7, 0.6, 1.0, 3.2, 1.6, 3.2, 1.0, 9.4, 0.6, 2.40]}
    - {method: ViPE, group: full, values: [0.4, 0.7, 0.4, 0.6, 4.8, 1.2, 0.7, 1.7, 14.8, 0.5, 2.59]}
    - {method: WildPose, group: full, values: [0.2, 0.3, 0.2, 0.4, 0.4, 0.5, 0.3, 0.5, 1.0, 0.2, 0.39]}

bonn:
  label: tab:bonn_tracking
  title: Tracking Performance on Bonn RGB-D Dynamic Dataset
  metric: ATE RMSE
  unit: cm
  lower_is_better: true
  columns: [Balloon, Balloon2, Crowd, Crowd2, Person, Person2, Moving, Moving2, Avg.]
  rows:
    - {method: MASt3R-SLAM, group: keyframe, values: [2.8, 3.1, 4.4, 6.6, 2.6, 1.9, 7.5, 2.8, 3.96]}
    - {method: VGGT, group: keyframe, values: [3.3, 3.5, 2.0, 2.1, 6.6, 27.1, 1.4, 4.0, 6.26]}
    - {method: pi3, group: keyframe, values: [1.5, 1.7, 2.7, 2.9, 3.6, 7.3, 1.4, 2.3, 2.92]}
    - {method: DROID-SLAM, group: full, values: [7.5, 4.1, 5.2, 6.5, 4.3, 5.4, 2.3, 4.0, 4.91]}
    - {method: WildGS-SLAM, group: full, values: [2.8, 2.4, 1.5, 2.3, 3.1, 2.7, 1.6, 2.2, 2.31]}
    - {method: MegaSaM, group: full, values: [3.7, 2.6, 1.6, 7.2, 4.1, 4.0, 1.4, 3.4, 3.51]}
    - {method: ViPE, group: full, values: [3.3, 2.7, 2.6, 3.9, 3.4, 3.8, 1.4, 2.3, 2.93]}
    - {method: WildPose, group: full, values: [2.6, 2.4, 1.4, 1.9, 4.0, 2.6, 1.3, 2.7, 2.36]}

tum_dynamic:
  label: tab:tum_tracking
  title: Tracking Performance on TUM RGB-D (dynamic) Dataset
  metric: ATE RMSE
  unit: cm
  lower_is_better: true
  columns: [f3/ws, f3/wx, f3/wr, f3/whs, Avg.]
  rows:
    - {method: MASt3R-SLAM, group: keyframe, values: [0.7, 1.7, 3.9, 3.7, 2.51]}
    - {method: VGGT, group: keyframe, values: [0.7, 1.5, 3.6, 2.0, 1.96]}
    - {method: pi3, group: keyframe, values: [0.9, 2.4, 3.8, 2.6, 2.44]}
    - {method: DROID-SLAM, group: full, values: [1.2, 1.6, 4.0, 2.2, 2.25]}
    - {method: WildGS-SLAM, group: full, values: [0.4, 1.3, 3.3, 1.6, 1.63]}
    - {method: MegaSaM, group: full, values: [0.6, 1.5, 2.6, 1.8, 1.63]}
    - {method: ViPE, group: full, values: [0.5, 1.3, 3.0, 1.6, 1.58]}
    - {method: WildPose, group: full, values: [0.6, 1.3, 2.7, 1.7, 1.57]}

pose_others:
  label: tab:pose_others
  title: Tracking Performance on Low-motion and Static benchmarks (averages)
  metric: ATE RMSE
  unit: m (Sintel scale-normalised)
  lower_is_better: true
  columns: [Sintel, TUM RGB-D static, 7-Scenes]
  notes: "VGGT and pi3 are evaluated on all frames on Sintel (dagger in the paper); WildPose's
    Sintel entry carries an unexplained star."
  rows:
    - {method: MASt3R-SLAM, group: keyframe, values: [null, 0.030, 0.047]}
    - {method: VGGT, group: keyframe, values: [0.072, 0.042, 0.058], flags: {Sintel: all frames}}
    - {method: pi3, group: keyframe, values: [0.047, 0.038, 0.052], flags: {Sintel: all frames}}
    - {method: DROID-SLAM, group: full, values: [0.030, 0.038, 0.049]}
    - {method: WildGS-SLAM, group: full, values: [0.049, 0.037, 0.051]}
    - {method: MegaSaM, group: full, values: [0.018, 0.066, 0.056]}
    - {method: ViPE, group: full, values: [0.028, 0.065, 0.050]}
    - {method: WildPose, group: full, values: [0.017, 0.027, 0.049]}

tum_static:
  label: tab:tum_static
  title: Tracking Performance on TUM RGB-D (static) Dataset
  metric: ATE RMSE
  unit: m
  lower_is_better: true
  columns: ["360", desk, desk2, floor, plant, room, rpy, teddy, xyz]
  notes: "No average column; the average is the 'TUM RGB-D static' column of tab:pose_others.
    The text quotes WildPose's floor as 0.020 m, the table 0.019 m; the mean of WildPose's row
    is 0.0261 m against 0.027 m in tab:pose_others."
  rows:
    - {method: MASt3R-SLAM, group: keyframe, values: [0.049, 0.016, 0.024, 0.025, 0.020, 0.061, 0.027, 0.041, 0.009]}
    - {method: VGGT, group: keyframe, values: [0.049, 0.023, 0.029, 0.084, 0.024, 0.095, 0.025, 0.033, 0.012]}
    - {method: pi3, group: keyframe, values: [0.065, 0.018, 0.028, 0.085, 0.026, 0.061, 0.024, 0.028, 0.011]}
    - {method: DROID-SLAM, group: full, values: [0.111, 0.018, 0.042, 0.021, 0.016, 0.049, 0.026, 0.048, 0.012]}
    - {method: WildGS-SLAM, group: full, values: [0.069, 0.018, 0.025, 0.023, 0.044, 0.061, 0.024, 0.058, 0.009]}
    - {method: MegaSaM, group: full, values: [0.055, 0.019, 0.040, 0.278, 0.038, 0.080, 0.024, 0.043, 0.013]}
    - {method: ViPE, group: full, values: [0.067, 0.024, 0.035, 0.320, 0.025, 0.048, 0.020, 0.038, 0.011]}
    - {method: WildPose, group: full, values: [0.057, 0.016, 0.024, 0.019, 0.018, 0.039, 0.018, 0.035, 0.009]}

7scenes:
  label: tab:7scenes
  title: Tracking Performance on 7-Scenes Dataset
  metric: ATE RMSE
  unit: m
  lower_is_better: true
  columns: [chess, fire, heads, office, pumpkin, kitchen, stairs]
  notes: "No average column; the average is the '7-Scenes' column of tab:pose_others."
  rows:
    - {method: MASt3R-SLAM, group: keyframe, values: [0.053, 0.025, 0.015, 0.097, 0.088, 0.041, 0.011]}
    - {method: VGGT, group: keyframe, values: [0.039, 0.027, 0.017, 0.098, 0.128, 0.059, 0.036]}
    - {method: pi3, group: keyframe, values: [0.034, 0.034, 0.017, 0.080, 0.118, 0.037, 0.047]}
    - {method: DROID-SLAM, group: full, values: [0.036, 0.027, 0.025, 0.066, 0.127, 0.040, 0.026]}
    - {method: WildGS-SLAM, group: full, values: [0.037, 0.032, 0.027, 0.054, 0.154, 0.037, 0.019]}
    - {method: MegaSaM, group: full, values: [0.040, 0.040, 0.024, 0.069, 0.147, 0.045, 0.025]}
    - {method: ViPE, group: full, values: [0.035, 0.027, 0.023, 0.070, 0.131, 0.039, 0.024]}
    - {method: WildPose, group: full, values: [0.038, 0.029, 0.024, 0.053, 0.142, 0.037, 0.023]}

scannet:
  label: tab:scannet
  title: Tracking Performance on ScanNet Dataset
  metric: ATE RMSE
  unit: cm
  lower_is_better: true
  columns: ["0000", "0059", "0106", "0169", "0181", "0207", Avg.]
  notes: "The caption says metres, but the magnitudes (DROID-SLAM 7.42, sourced from GO-SLAM)
    are centimetres; stored as cm. MegaSaM ran out of memory on 0000 (null)."
  rows:
    - {method: DROID-SLAM, group: full, values: [5.48, 9.00, 6.76, 7.89, 7.41, 7.97, 7.42]}
    - {method: WildGS-SLAM, group: full, values: [5.74, 8.15, 9.15, 8.31, 7.17, 7.31, 7.64]}
    - {method: MegaSaM, group: full, values: [null, 8.56, 37.35, 10.16, 8.35, 8.54, null], flags: {"0000": OOM}}
    - {method: WildPose, group: full, values: [6.11, 8.07, 6.75, 8.01, 6.56, 7.36, 7.14]}

runtime:
  label: tab:time_analysis
  title: Run time and memory usage on Wild-SLAM (RTX 4090)
  metric: runtime
  unit: mixed
  columns: ["ATE [cm]", "Avg. fps", "Peak GPU Use [GiB]"]
  higher_is_better: [false, true, false]
  notes: "fps = total frames / total running time; MegaSaM's includes depth preprocessing but
    not its video-depth optimisation."
  rows:
    - {method: DROID-SLAM, group: full, values: [16.17, 11.27, 7.52]}
    - {method: WildGS-SLAM, group: full, values: [0.46, 0.49, 14.65]}
    - {method: MegaSaM, group: full, values: [2.40, 1.86, 21.87]}
    - {method: ViPE, group: full, values: [2.59, 6.44, 13.45]}
    - {method: WildPose, group: full, values: [0.39, 2.98, 18.62]}

bonn_depth:
  label: table:sintel_depth
  title: Long-video Depth Estimation on Bonn RGB-D Dynamic (all 8 sequences, stride 10)
  metric: depth
  unit: mixed
  columns: [Abs.Rel., Log-RMSE, "delta1.25 [%]"]
  higher_is_better: [false, false, true]
  rows:
    - {method: DA-v2, group: mono, values: [0.16, 0.24, 91.1]}
    - {method: PPD, group: mono, values: [0.15, 0.24, 94.6]}
    - {method: DepthCrafter, group: video, values: [0.19, 0.26, 86.8]}
    - {method: Video-Depth-Anything, group: video, values: [0.14, 0.23, 95.7]}
    - {method: MegaSaM, group: pose+depth, values: [0.13, 0.23, 94.5]}
    - {method: WildPose, group: pose+depth, values: [0.12, 0.22, 96.3]}

ablation:
  label: tab:ablation
  title: WildPose Ablation Study (average ATE RMSE per dataset)
  metric: ATE RMSE
  unit: cm
  columns: [Mix. Ft., Mot. Mask, GBA Dep. Off, Wild-SLAM, Bonn, TUM]
  notes: "The first three columns are switches (1 = on). The full model's Bonn / TUM averages
    (2.50 / 1.54) differ from the main tables (2.36 / 1.57)."
  rows:
    - {method: "no Mix.Ft, no Mot.Mask", group: ablation, values: [0, 0, 1, 2.16, 5.58, 2.10]}
    - {method: "no Mot.Mask", group: ablation, values: [1, 0, 1, 0.76, 2.61, 1.58]}
    - {method: "no Mix.Ft", group: ablation, values: [0, 1, 1, 0.61, 2.55, 1.66]}
    - {method: "GBA depth prior on", group: ablation, values: [1, 1, 0, 2.34, 2.60, 2.13]}
    - {method: WildPose, group: ablation, values: [1, 1, 1, 0.39, 2.50, 1.54]}
