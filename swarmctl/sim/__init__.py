"""Pure array math for the surrogate world: dynamics, observations, rewards. No pydantic, asyncio or mavsdk."""
