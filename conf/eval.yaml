# compo eval: roll a trained policy out on its run's train and zero-shot tasks, or the scripted
# expert on any tasks (policy=scripted tasks=[...]).
defaults:
  - shared
  - policy: null
  - _self_
  - experiment: null
  - debug: null

run: null                  # run directory; null: the one the other overrides name (as compo train)
tasks: null                # policy=scripted: all | [IIWA_Box_None_Push, ...] | a split file | train | test
episodes: 1                # episodes per task (the paper: 1; the paper's code: 10)
video: false               # a GIF of episode 0 per task in <run>/eval/videos/ (needs MUJOCO_GL)
eval:
  episodes: ${episodes}    # `episodes=` and `video=` are short for these two
  seed: 0                  # episode k of every task starts from env seed seed + k
  workers: 2               # env processes; one batched policy call per step for all tasks
  reset_on_terminate: true # an early Push termination resets and runs on to env.horizon steps
  tasks_per_pool: null     # envs built at once (null: every task; each costs ~35 MB)
  video: ${video}
  video_size: 128          # frame width and height in pixels
  video_every: 5           # render every k-th step
