command: python -m pse_jax.sweep env=wildlife env.size=5 env.obs=egocentric env.noise=0
  alg.network=mpn pse=none,pse seeds=8 progress=false
argv:
- env=wildlife
- env.size=5
- env.obs=egocentric
- env.noise=0
- alg.network=mpn
- pse=none,pse
- seeds=8
- progress=false
swept:
  pse:
  - none
  - pse
level_key: env.noise
cells:
- name: pse=none
  group: 0
  values:
    pse: none
- name: pse=pse
  group: 1
  values:
    pse: pse
