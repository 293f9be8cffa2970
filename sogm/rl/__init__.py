"""Learned navigation policies: a fast 2D Gymnasium environment over the simulator's worlds and crowds, PPO
(stable-baselines3) with the scan, the goal and optionally a forecast grid as observations, and a search over
reward weights (Eureka's loop with CMA-ES as the proposer). docs/rl.md describes it.

    config.py     EnvConfig: the robot (differential drive with a Jackal's limits, or the holonomic disc),
                  the scan, the forecast observation, the reward weights, the episodes
    raycast.py    the planar scan: rays against the world's segments and discs (walls, furniture, people)
    rewards.py    the reward terms, small functions of the environment's state
    forecast.py   the egocentric forecast grid (constant velocity of the seen people, or the oracle)
    env.py        NavEnv (gymnasium.Env) over `sogm nav`'s episodes, and make_vec_env
    train.py      PPO training with checkpoints, resume and TensorBoard logs
    evaluate.py   a policy on navigation episodes (fast 2D), as sogm.navigation's EpisodeResults
    search.py     the reward search: candidates, short trainings, fitness, per-term reflection, proposers
    full_sim.py   a policy in the full 3D simulator (`sogm nav --policy`)
"""
