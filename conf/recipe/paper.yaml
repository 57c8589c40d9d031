# @package _global_
# The recipe of the 2026-12-14 policy (policies/lalo-2026-12-14-h100-iter2125): the paper's setup as
# conf/env, conf/reward and conf/agent write it. Any zero velocity command stands; Table II alone.
recipe:
  name: paper
