"""Mission files: typed models, the one loader, formation shapes."""

from swarmctl.mission.load import dump_mission, load_mission, mission_from_dict, mission_from_yaml
from swarmctl.mission.models import Mission

__all__ = ["Mission", "dump_mission", "load_mission", "mission_from_dict", "mission_from_yaml"]
