"""The WorldPlanner agent: learned world model + play prior + image reward, planned with MCTS
and tracked with CEM-MPC (:mod:`wpjax.agent.core`), run in closed loop on the simulator
(:mod:`wpjax.agent.episode`)."""

from wpjax.agent.core import (
    Agent,
    AgentConfig,
    AgentFrame,
    AgentParams,
    AgentState,
    EnvState,
    image_distance,
    image_drift,
    state_value,
)
from wpjax.agent.episode import (
    AgentEpisode,
    agent_episode,
    external_episode,
    external_episodes,
    plan_spec,
    run_agent,
)

__all__ = [
    "Agent",
    "AgentConfig",
    "AgentEpisode",
    "AgentFrame",
    "AgentParams",
    "AgentState",
    "EnvState",
    "agent_episode",
    "external_episode",
    "external_episodes",
    "image_distance",
    "image_drift",
    "plan_spec",
    "run_agent",
    "state_value",
]
