"""The collector: policy + safety rule in the simulator, logged into shards; parallel and resumable."""
from datatools.sim.policy import Observation, Policy, PolicyOutput, sensor_only
from .plan import EpisodePlan, plan_episodes, split_by_family
from .collector import CollectConfig, EpisodeRunner, NullSink, COLLECTOR_VERSION
from .run import collect, drive, CollectSummary, discard_temp_shards, episodes_present, exit_with_parent
