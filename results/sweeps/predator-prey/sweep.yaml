command: python -m pse_jax.sweep env=predator_prey env.noise=0,1,2,4 env.noise_mean=null,0
  pse=none,da,pse seeds=8 progress=false
argv:
- env=predator_prey
- env.noise=0,1,2,4
- env.noise_mean=null,0
- pse=none,da,pse
- seeds=8
- progress=false
swept:
  env.noise:
  - '0'
  - '1'
  - '2'
  - '4'
  env.noise_mean:
  - 'null'
  - '0'
  pse:
  - none
  - da
  - pse
level_key: env.noise
cells:
- name: env.noise=0+env.noise_mean=null+pse=none
  group: 0
  values:
    env.noise: 0.0
    env.noise_mean: null
    pse: none
- name: env.noise=0+env.noise_mean=0+pse=none
  group: 0
  values:
    env.noise: 0.0
    env.noise_mean: 0
    pse: none
- name: env.noise=1+env.noise_mean=null+pse=none
  group: 0
  values:
    env.noise: 1.0
    env.noise_mean: null
    pse: none
- name: env.noise=1+env.noise_mean=0+pse=none
  group: 0
  values:
    env.noise: 1.0
    env.noise_mean: 0
    pse: none
- name: env.noise=2+env.noise_mean=null+pse=none
  group: 0
  values:
    env.noise: 2.0
    env.noise_mean: null
    pse: none
- name: env.noise=2+env.noise_mean=0+pse=none
  group: 0
  values:
    env.noise: 2.0
    env.noise_mean: 0
    pse: none
- name: env.noise=4+env.noise_mean=null+pse=none
  group: 0
  values:
    env.noise: 4.0
    env.noise_mean: null
    pse: none
- name: env.noise=4+env.noise_mean=0+pse=none
  group: 0
  values:
    env.noise: 4.0
    env.noise_mean: 0
    pse: none
- name: env.noise=0+env.noise_mean=null+pse=da
  group: 1
  values:
    env.noise: 0.0
    env.noise_mean: null
    pse: da
- name: env.noise=0+env.noise_mean=0+pse=da
  group: 1
  values:
    env.noise: 0.0
    env.noise_mean: 0
    pse: da
- name: env.noise=1+env.noise_mean=null+pse=da
  group: 1
  values:
    env.noise: 1.0
    env.noise_mean: null
    pse: da
- name: env.noise=1+env.noise_mean=0+pse=da
  group: 1
  values:
    env.noise: 1.0
    env.noise_mean: 0
    pse: da
- name: env.noise=2+env.noise_mean=null+pse=da
  group: 1
  values:
    env.noise: 2.0
    env.noise_mean: null
    pse: da
- name: env.noise=2+env.noise_mean=0+pse=da
  group: 1
  values:
    env.noise: 2.0
    env.noise_mean: 0
    pse: da
- name: env.noise=4+env.noise_mean=null+pse=da
  group: 1
  values:
    env.noise: 4.0
    env.noise_mean: null
    pse: da
- name: env.noise=4+env.noise_mean=0+pse=da
  group: 1
  values:
    env.noise: 4.0
    env.noise_mean: 0
    pse: da
- name: env.noise=0+env.noise_mean=null+pse=pse
  group: 2
  values:
    env.noise: 0.0
    env.noise_mean: null
    pse: pse
- name: env.noise=0+env.noise_mean=0+pse=pse
  group: 2
  values:
    env.noise: 0.0
    env.noise_mean: 0
    pse: pse
- name: env.noise=1+env.noise_mean=null+pse=pse
  group: 2
  values:
    env.noise: 1.0
    env.noise_mean: null
    pse: pse
- name: env.noise=1+env.noise_mean=0+pse=pse
  group: 2
  values:
    env.noise: 1.0
    env.noise_mean: 0
    pse: pse
- name: env.noise=2+env.noise_mean=null+pse=pse
  group: 2
  values:
    env.noise: 2.0
    env.noise_mean: null
    pse: pse
- name: env.noise=2+env.noise_mean=0+pse=pse
  group: 2
  values:
    env.noise: 2.0
    env.noise_mean: 0
    pse: pse
- name: env.noise=4+env.noise_mean=null+pse=pse
  group: 2
  values:
    env.noise: 4.0
    env.noise_mean: null
    pse: pse
- name: env.noise=4+env.noise_mean=0+pse=pse
  group: 2
  values:
    env.noise: 4.0
    env.noise_mean: 0
    pse: pse
