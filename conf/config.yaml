# lalo-train: the paper's training setup. Every group can be swapped or overridden from the
# command line, e.g.  lalo-train variant=fixed_offset_ref num_envs=4096 reward.terms.foot_slip.weight=-0.5
defaults:
  - base_config          # the typed schema of all of it (lalo.learning.schemas): Hydra checks every key and type
  - env: lalo            # LaloEnv (commands, actions, observations, terminations, upper_body_curriculum, reference)
  - reward: lalo         # Table II
  - randomization: lalo  # Table III
  - agent: ppo           # Table IV (PPO + history estimator)
  - recipe: omni_task    # omni_task (omni + the box task) | omni (every direction, stepping in place) | paper
  - _self_
  - variant: lalo        # ablation arm of §IV-B: lalo | fixed_offset_ref | fixed_offset_no_ref
  - experiment: null     # optional bundles of overrides (conf/experiment/*.yaml)

seed: 1
device: auto             # auto = cuda if available, else cpu
num_envs: 4096
max_iterations: 1500
max_wall_s: null         # stop after this many seconds of training (with a checkpoint), whatever max_iterations says
save_interval: 50        # iterations between checkpoints (all kept)
resume: null             # a run directory or a model_*.pt checkpoint to continue from (max_iterations more);
                         # auto: continue this run directory up to max_iterations in all, skip it if finished
export: true             # write policy.pt / policy.onnx / policy.json at the end
console: line            # line: one line per iteration | full: rsl-rl's block | none
profile_iterations: 0    # > 0: torch.profiler over that many iterations -> profile.txt, profile_trace.json
run_name: ${variant.name}_s${seed}

hydra:
  # .hydra/ in a new run directory; .hydra.resume<k>/ where a run was started before (a resume into the
  # same directory never rewrites the original record: lalo.learning.run_record)
  output_subdir: ${lalo_record_subdir:${hydra.runtime.output_dir}}
  run:
    dir: runs/${now:%Y-%m-%d_%H-%M-%S}_${run_name}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${run_name}
  job:
    chdir: false
