command: python -m pse_jax.sweep env=formation alg=maddpg pse=none alg.explore_std=0.1,0.3
  alg.grad_steps=8,32 seeds=2 total_steps=48000 progress=false
argv:
- env=formation
- alg=maddpg
- pse=none
- alg.explore_std=0.1,0.3
- alg.grad_steps=8,32
- seeds=2
- total_steps=48000
- progress=false
swept:
  alg.explore_std:
  - '0.1'
  - '0.3'
  alg.grad_steps:
  - '8'
  - '32'
level_key: alg.explore_std
cells:
- name: alg.explore_std=0.1+alg.grad_steps=8
  group: 0
  values:
    alg.explore_std: 0.1
    alg.grad_steps: 8
- name: alg.explore_std=0.1+alg.grad_steps=32
  group: 1
  values:
    alg.explore_std: 0.1
    alg.grad_steps: 32
- name: alg.explore_std=0.3+alg.grad_steps=8
  group: 2
  values:
    alg.explore_std: 0.3
    alg.grad_steps: 8
- name: alg.explore_std=0.3+alg.grad_steps=32
  group: 3
  values:
    alg.explore_std: 0.3
    alg.grad_steps: 32
