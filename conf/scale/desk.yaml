# @package _global_
# Desk: the paper's study on one 2-core desktop CPU (no GPU). The same observations, the four
# modality masks, both ResNet-18 encoders, DDPM training (100 steps) and DDIM-10 sampling as
# scale=paper.
# Departures, each with its reason (docs/desk_scale.md has the measured effect of each):
scale_name: desk
task:
  n_demos: 100                 # the paper's count, all of them trained on ...
  n_val_demos: 10              # ... validation episodes come in addition (the next seeds)
  # Departure 1, scene density: 16-20 obstacles per shelf instead of the paper's 25-28, so
  # that demonstrations are short enough to collect (and episodes to evaluate) on 2 cores.
  # Demonstrations, learning curve and evaluation all use this density.
  dataset_path: data/${task.name}_desk_operator/demos.zarr
  env:
    n_obstacles: [16, 20]
    # Departure 7, arm stiffness: the simulated arm's Cartesian TCP stiffness is 1000 N/m
    # (damping 87 N s/m, the default damping ratio) instead of the simulator's default 3000 N/m
    # (the paper does not fix it). At 3000 N/m ~9 mm of command lead against a blocked object
    # already exceeds the 26 N limit, and a learned policy's in-contact command error is ~11 mm;
    # at 1000 N/m the same error costs ~11 N. The oracle succeeds as often (110 of 114 attempts).
    physics: {kp_lin: 1000.0, damping_lin: 87.0}
  # Departure 8, perturbed demonstrations: 40 % of the expert's chunks are executed with a
  # random horizontal offset (sigma 8 mm, at most 16 mm, ramped over the chunk) while the
  # buffer records the expert's own commands, so the demonstrations show how to recover from
  # the few-millimetre errors a learned policy makes (docs/sim.md, "Perturbed demonstrations").
  # Departure 11, the way back to home: in half of the demonstrations the carry's last chunk
  # before home is executed 5-10 cm further out along -x, so the TCP passes home with the target
  # held and the recorded commands lead straight back to it (at the carrying speed). Policies
  # that carried the target out kept pulling past home to the workspace edge (x = -0.20 m),
  # where no demonstration had been.
  # With the operator as the demonstrator (departure 10) the chunk offsets of departure 8 are
  # off (p_chunk 0): the operator makes and corrects its own few-millimetre errors, and the offsets
  # cost kept demonstrations (train_seed 20-39: 12 of 20 with them, 13 without; the same
  # reaction content) (docs/expert.md). The oracle's demonstrations used p_chunk 0.4.
  collect_perturbation: {p_chunk: 0.0, sigma: 0.008, max_offset: 0.016, p_overshoot: 0.5,
                         overshoot_min: 0.05, overshoot_max: 0.10}
  # Departure 10, the demonstrator: the operator (forcediff/operator/agent.py), which decides
  # only from the policy's observations, the excessive-force image and fixed task knowledge,
  # as the paper's teleoperator did (docs/expert.md); the oracle (agent=oracle, the scripted
  # expert with the simulator's state and lookahead) demonstrated the earlier desk studies,
  # whose policies could not learn its decisions (docs/desk_scale.md). At home it lifts the
  # retrieved target steadily by 1.5 cm over 1.6 s, then releases it (the lift starts once the
  # TCP is within 1 cm of home): a still dwell looks the same at its first step and its last,
  # so a cloned policy cannot tell from its observations when to let go; the height can.
  # Its pushes keep a 2 cm command lead, and so do its sweeps that press on an obstacle in front
  # of the target (8 mm forward, eased with the load): at this 1000 N/m arm a blocked push or
  # sweep tops out near 24 N, past the warning's 20.8 N and short of F_net's 26 N, so the
  # demonstrations hold warnings answered by a reaction (train_seed 0-59: 10 of 39 successes,
  # against 4 of 37 with the 1 cm lead and sweeps from the TCP; no failed reaction in a kept
  # demonstration) (docs/expert.md).
  agent:
    _target_: forcediff.operator.agent.OperatorAgent
    home_dwell_s: 1.6
    home_lift_m: 0.015
    home_settle_m: 0.01
    push_lead_m: 0.02
    sweep_lead_m: 0.02
    sweep_fwd_m: 0.008
data:
  batch_size: 64               # the paper's batch
  # Departure 12, windows up to the end of each demonstration: a training window may start at
  # any step up to the last (pad_after = horizon - n_obs_steps = 14; Diffusion Policy's 7 never
  # makes a demonstration's last 7 steps a window's current step, so the release at the very
  # end was only ever the 8th executed action of a single window per demonstration).
  pad_after: 14
training:
  # Departure 2, the training budget: a fixed step count, the same for every policy:
  # num_epochs x max_steps_per_epoch = 6000 optimiser steps of batch 64 (~11 passes over the
  # ~34k training windows; the paper trains 200 epochs), under 60 min per policy at the frozen
  # encoders' step (departure 13: 0.46-0.53 s quiet, 2 threads, i.e. 46-53 min; 1600 steps at
  # the end-to-end step's 1.8-2.6 s before them). An "epoch" here is one twelfth of the budget,
  # so checkpoints and the learning curve (every 3 epochs) fall at fixed steps.
  num_epochs: 12
  max_steps_per_epoch: 500
  lr_warmup_steps: 100
  val_max_batches: 16
  # fp32: bf16 autocast only pays on CPUs with native bf16 (AVX-512 BF16 / AMX); on an AVX2-only
  # CPU the bf16 convolutions fall back to a reference kernel that is ~25x slower.
  bf16: false
policy:
  # Departure 13, pre-trained encoders: both ResNet-18s start from weights pre-trained on
  # simulated frames and contacts (forcediff-pretrain, data/encoders/; the study's pretrain stage
  # builds them when missing) instead of ImageNet weights (the paper's; nothing is downloaded
  # here), and stay frozen: training computes each frame's features once (a cache beside the
  # buffer) and runs only the rest of the network, a 3.4x cheaper step. Against random
  # encoders and against the same weights fine-tuned, at one wall budget (wrench_tactile,
  # eval_seed 40-49), frozen gave the fewest excessive-force failures (2 vs 4 and 3), the most
  # grasps carried out of the shelf (4 vs 2 and 0), a 4 mm median offset at the target's depth
  # (27 and 21 mm) and 2-9x the force inputs' influence; none of the three succeeded
  # (docs/desk_scale.md).
  camera_pretrained: sim
  tactile_pretrained: sim
  freeze_camera: true
  freeze_tactile: true
  # Departure 3, camera resolution: the 128x128 image is area-resized to 64x64 and cropped to
  # 58x58 (the paper's ~0.9 crop ratio) instead of cropped to 116x116: the camera ResNet-18 is
  # ~60 % of a training step on a CPU, and its cost scales with the pixels.
  camera_resize: [64, 64]
  crop_size: [58, 58]
  # Departure 4, U-Net width: [128, 256, 512] instead of [512, 1024, 2048] (a quarter of the
  # width; ~16x fewer U-Net weights).
  down_dims: [128, 256, 512]
  # Departure 5, action representation: the network's target for x and y is the commanded
  # position minus the current TCP position; the height, orientation and suction stay absolute
  # (the policy still outputs absolute TCP poses). Its normalised unit in x, y is centimetres
  # instead of tens of centimetres, so the sampler's residual error costs millimetres, which the
  # TCP stiffness turns into newtons. The height stays absolute so that the expert's lift at home
  # has an anchor: with a relative height every chunk's height error adds to the last one.
  action_position: relative_xy
  # Departure 6, what the denoiser regresses: the clean action sequence x_0 ("sample") instead
  # of the noise (the paper's epsilon). Within a desk budget an epsilon model leaves DDIM-10
  # samples jittery (command steps of 30-100 mm, ~10x the expert's) with the suction command a
  # coin flip; an x_0 model after 400 steps is closer to the expert than the epsilon model
  # after 1600 (open-loop median position error 9.9 vs 22.2 mm, suction disagreement 9 vs 22 %).
  prediction_type: sample
  # Departure 9, an auxiliary training loss: a small head on the current camera feature learns
  # the target's position relative to the TCP (privileged simulator label, training only; the
  # policy's inputs and inference are unchanged), standardised per component, weight 0.1. The
  # desk policies reach the target's depth 29-67 mm beside it: their camera features do not
  # say where the target is (docs/desk_scale.md).
  aux_target:
    enabled: true
