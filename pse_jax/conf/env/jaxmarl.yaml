# Any JaxMARL MultiAgentEnv with homogeneous agents and discrete actions (envs/jaxmarl.py);
# needs the bench extra: pip install -e ".[bench]". Identity group unless declared in code.
name: jaxmarl
scenario: MPE_simple_spread_v3
done_is_truncation: true   # JaxMARL's MPE episodes end only at the time limit
