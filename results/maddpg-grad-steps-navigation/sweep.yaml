command: python -m pse_jax.sweep env=cooperative_navigation alg=maddpg alg.grad_steps=2,8
  seeds=8 progress=false
argv:
- env=cooperative_navigation
- alg=maddpg
- alg.grad_steps=2,8
- seeds=8
- progress=false
swept:
  alg.grad_steps:
  - '2'
  - '8'
level_key: alg.grad_steps
cells:
- name: alg.grad_steps=2
  group: 0
  values:
    alg.grad_steps: 2
- name: alg.grad_steps=8
  group: 1
  values:
    alg.grad_steps: 8
