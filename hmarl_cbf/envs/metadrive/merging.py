"""Our multi-agent on-ramp merging scenario (MetaDrive has none), on MetaDrive's own blocks.

Map (driving left to right, the ramp joins from the right)::

    FirstPGBlock ">"->">>"->">>>" | InRampOnStraight "r" (block 1)                    | Straight (block 2)
    main  ========================== 1r0_0_ == acceleration lane == 1r0_1_ == 1r0_2_ ====== 2S0_0_ (destination)
    ramp           1r1_0_ -- straight -- 1r1_1_ ~bend~ 1r1_2_ -- 1r1_3_ ~bend~ (becomes lane 2 of 1r0_0_->1r0_1_)

Vehicles spawn on the main road (``>>``→``>>>``, ``lane_num`` lanes) and at the start of the
ramp (``1r1_0_``→``1r1_1_``, one lane); every destination is the end of the main road. The
acceleration lane ends 40 m after the merge point: a ramp vehicle that has not merged left by
then leaves the road. Reward and termination are MetaDrive's ``MultiAgentMetaDrive`` ones,
as in the intersection and roundabout envs.

MetaDrive's ``SpawnManager`` assumes every spawn road has ``lane_num`` lanes and
``exit_length − 10`` m; the ramp has one lane, so :class:`MergingSpawnManager` reads both per
road from the built map. ``InRampOnStraight`` hard-codes a 15 m ramp entry (room for one
spawn slot); :class:`MergeRamp` makes it a per-instance length.
"""

import copy
import math

from metadrive.component.map.pg_map import PGMap
from metadrive.component.pgblock.first_block import FirstPGBlock
from metadrive.component.pgblock.ramp import InRampOnStraight
from metadrive.component.pgblock.straight import Straight
from metadrive.component.road_network import Road
from metadrive.envs.marl_envs.multi_agent_metadrive import MultiAgentMetaDrive
from metadrive.manager.base_manager import BaseManager
from metadrive.manager.pg_map_manager import PGMapManager
from metadrive.manager.spawn_manager import SpawnManager
from metadrive.utils import Config

RAMP_BLOCK_INDEX = 1  # FirstPGBlock is block 0, the ramp block 1, the exit straight block 2
MAIN_SPAWN_ROAD = Road(FirstPGBlock.NODE_2, FirstPGBlock.NODE_3)
# first (straight) part of the ramp; part 1 of the "r" block holds the ramp lanes
RAMP_SPAWN_ROAD = Road(InRampOnStraight.node(RAMP_BLOCK_INDEX, 1, 0), InRampOnStraight.node(RAMP_BLOCK_INDEX, 1, 1))

MERGING_CONFIG = dict(
    num_agents=15,
    spawn_roads=[MAIN_SPAWN_ROAD, RAMP_SPAWN_ROAD],
    map_config=dict(
        exit_length=80,  # FirstPGBlock length; spawn road ">>"->">>>" is exit_length - 10 m long
        lane_num=2,  # lanes of the main road (the ramp always has one lane)
        ramp_entry_length=40,  # straight part at the ramp's start (stock InRampOnStraight: 15 m)
        acc_lane_length=40,  # acceleration lane length, Parameter.length of the block (stock range 20-40)
        merge_taper_length=20,  # Parameter.extension_length (stock range 20-40)
        after_merge_length=80,  # straight road after the merge, ends at the destination
    ),
    top_down_camera_initial_x=150,
    top_down_camera_initial_y=0,
    top_down_camera_initial_z=160,
)


class MergeRamp(InRampOnStraight):
    """InRampOnStraight whose straight entry part (RAMP_LEN) can be set per instance.

    The stock block hard-codes InRampOnStraight.RAMP_LEN (15 m) in one assertion used by the traffic manager, so
    that method is re-implemented with the instance value.  Everything else is the stock geometry.
    """
    def __init__(self, *args, ramp_len=None, **kwargs):
        if ramp_len is not None:
            self.RAMP_LEN = ramp_len  # shadows the class attribute, read by _try_plug_into_previous_block
        super().__init__(*args, **kwargs)

    def get_intermediate_spawn_lanes(self):
        socket_lane = self.get_socket(0).get_positive_lanes(self.block_network)[0]
        lanes = [ls for ls in super(InRampOnStraight, self).get_intermediate_spawn_lanes() if socket_lane not in ls]
        assert sum(abs(l.length - self.RAMP_LEN) <= 0.1 for ls in lanes for l in ls) >= 1
        return lanes


class MergingMap(PGMap):
    def _generate(self):
        cfg = self.config
        parent, world = self.engine.worldNP, self.engine.physics_world
        assert len(self.road_network.graph) == 0, "The map is not empty, create a new map to read the config"

        first = FirstPGBlock(
            self.road_network, cfg[self.LANE_WIDTH], cfg[self.LANE_NUM], parent, world, length=cfg["exit_length"]
        )
        self.blocks.append(first)

        # the ramp joins directly behind the first block: its part-0 "extend road" already is a straight stretch of
        # main road running beside the ramp, so no extra "S" is needed in front of it
        ramp = MergeRamp(
            RAMP_BLOCK_INDEX,
            first.get_socket(index=0),
            self.road_network,
            random_seed=1,
            ignore_intersection_checking=False,
            ramp_len=cfg["ramp_entry_length"]
        )
        ok = ramp.construct_from_config(
            dict(length=cfg["acc_lane_length"], extension_length=cfg["merge_taper_length"]), parent, world
        )
        assert ok, "ramp block overlaps other roads"
        self.blocks.append(ramp)

        # straight after the merge; the end of its socket is every agent's destination
        exit_road = Straight(
            RAMP_BLOCK_INDEX + 1, ramp.get_socket(index=0), self.road_network, random_seed=1,
            ignore_intersection_checking=False
        )
        ok = exit_road.construct_from_config(dict(length=cfg["after_merge_length"]), parent, world)
        assert ok, "exit straight overlaps other roads"
        self.blocks.append(exit_road)


class MergingMapManager(PGMapManager):
    def reset(self):
        config = self.engine.global_config
        if len(self.spawned_objects) == 0:
            _map = self.spawn_object(MergingMap, map_config=config["map_config"], random_seed=None)
        else:
            assert len(self.spawned_objects) == 1, "It is supposed to contain one map in this manager"
            _map = self.spawned_objects.values()[0]
        self.load_map(_map)
        self.current_map.spawn_roads = config["spawn_roads"]


class MergingSpawnManager(SpawnManager):
    """Spawn manager that reads the lane count and length of every spawn road from the built map.

    The stock SpawnManager assumes every spawn road has map_config["lane_num"] lanes and
    exit_length - 10 m of length; the ramp has one lane and its own length, so the slots are filled lazily at the
    first reset (the map manager, PRIORITY 0, is reset before this manager, PRIORITY 1).
    """
    def __init__(self):
        BaseManager.__init__(self)  # skip SpawnManager.__init__: it needs the uniform-lane assumption
        self.initialized = True
        self.num_agents = self.engine.global_config["num_agents"]
        self.spawn_roads = list(self.engine.global_config["spawn_roads"])
        self._init_agent_configs = copy.copy(self.engine.global_config["agent_configs"])
        self.available_agent_configs = None
        self.safe_spawn_places = {}
        self.need_update_spawn_places = True
        self.spawn_places_used = []
        self.destination_node = None

    def _fill_slots(self):
        network = self.engine.current_map.road_network
        agent_configs, safe_places = [], []
        for road in self.spawn_roads:
            lanes = road.get_lanes(network)
            n_slots = int(math.floor(min(l.length for l in lanes) / self.RESPAWN_REGION_LONGITUDE))
            assert n_slots > 0, f"spawn road {road} is shorter than one slot"
            for lane in lanes:
                for j in range(n_slots):
                    cfg = Config(
                        dict(
                            identifier="|".join(str(s) for s in lane.index + (j, )),
                            config=dict(
                                spawn_lane_index=lane.index,
                                spawn_longitude=(j + 0.5) * self.RESPAWN_REGION_LONGITUDE,
                                spawn_lateral=0
                            ),
                        ),
                        unchangeable=True
                    )
                    agent_configs.append(cfg)
                    if j == 0:  # respawn only at the upstream end of a spawn road
                        safe_places.append(copy.deepcopy(cfg))
        if self.num_agents not in (None, -1):
            assert self.num_agents <= len(agent_configs), \
                f"Too many agents: {self.num_agents} > {len(agent_configs)} spawn slots"
        self.available_agent_configs = agent_configs
        self.safe_spawn_places = {p["identifier"]: p for p in safe_places}
        last_block = self.engine.current_map.blocks[-1]
        self.destination_node = last_block.get_socket(0).positive_road.end_node

    def reset(self):
        if self.available_agent_configs is None:
            self._fill_slots()
        super().reset()

    def update_destination_for(self, agent_id, vehicle_config):
        # everybody, main road or ramp, drives to the end of the main road
        vehicle_config["destination"] = self.destination_node
        return vehicle_config


class MultiAgentMergingEnv(MultiAgentMetaDrive):
    @staticmethod
    def default_config() -> Config:
        return MultiAgentMetaDrive.default_config().update(MERGING_CONFIG, allow_add_new_key=True)

    def setup_engine(self):
        super().setup_engine()
        self.engine.update_manager("map_manager", MergingMapManager())
        self.engine.update_manager("spawn_manager", MergingSpawnManager())
