# The CompoSuite environment settings of the benchmark and its datasets.
horizon: 500          # episode length; truncation at the horizon
controller: joint     # joint-position deltas (the only controller of the datasets)
reward_shaping: true  # staged dense rewards; false: 1 at success, else 0 (collect, eval, PPO)
task_id_obs: true     # 93-dim observations with the 16 one-hot task ids (77 without)
