"""Write an in-process sim game into an mcap bag (rosbag2 layout), at the agent rate.

Topics carry the names the bridge node publishes in the sim profile, so the bag
opens in the same tools as a recording of the node graph: joint states of both
robots, the puck mocap pose (table frame), both joint commands and the game status.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from airli_ros.bags.record import BagWriter

__all__ = ["GameBagRecorder", "game_topics"]



def game_topics() -> dict[str, dict[str, str]]:
    """Per robot: role -> topic name, from params/topics_sim.yaml."""
    from airli_ros.core.topics import load_topics

    out = {}
    for robot in ("iiwa_1", "iiwa_2"):
        tc = load_topics("topics_sim", robot)
        out[robot] = {"joint_states": tc.joint_states, "joint_command": tc.joint_command,
                      "puck_pose": tc.puck_pose, "game_status": tc.game_status,
                      "joint_names": list(tc.joint_names)}
    return out


TYPES = {
    "joint_states": "sensor_msgs/msg/JointState",
    "joint_command": "trajectory_msgs/msg/JointTrajectory",
    "puck_pose": "geometry_msgs/msg/PoseStamped",
    "game_status": "airli_msgs/msg/GameStatus",
}


class _ExactCdr:
    """Trims the bytes rclpy's ``serialize_message`` leaves after a message.

    rclpy 7.1.6 returns some serialised messages (JointState, JointTrajectory) with
    trailing bytes past the CDR payload; DDS sends the exact payload, and strict
    readers (the ``rosbags`` package) reject the longer form. The exact length is the
    longest 4-byte-aligned prefix that a strict CDR reader accepts.
    """

    def __init__(self) -> None:
        try:
            from rosbags.typesys import Stores, get_typestore

            self._store: Any = get_typestore(Stores.ROS2_JAZZY)
        except ImportError:  # without rosbags the bytes are kept as rclpy gives them
            self._store = None
        self._known: dict[str, int] = {}

    def trim(self, data: bytes, msg: Any) -> bytes:
        if self._store is None:
            return data
        module = type(msg).__module__.split(".")
        type_str = f"{module[0]}/msg/{type(msg).__name__}"
        if type_str not in self._store.types:
            return data
        for cut in range(0, 17, 4):
            candidate = data[: len(data) - cut] if cut else data
            try:
                self._store.deserialize_cdr(candidate, type_str)
            except Exception:  # noqa: BLE001 -- not the exact length yet
                continue
            return candidate
        return data


class GameBagRecorder:
    """Records (observation, commands) pairs of an in-process game.

    Args:
        path: the ``.mcap`` file to write (must not exist).
    """

    def __init__(self, path: str | Path) -> None:
        from rclpy.serialization import serialize_message

        self._raw_ser = serialize_message
        self._exact = _ExactCdr()
        self._topics = game_topics()
        self.writer = BagWriter(path)
        for role, type_str in TYPES.items():
            robots = ("iiwa_1",) if role in ("puck_pose", "game_status") else ("iiwa_1", "iiwa_2")
            for robot in robots:
                self.writer.add_topic(self._topics[robot][role], type_str)

    def _ser(self, msg: Any) -> bytes:
        return self._exact.trim(self._raw_ser(msg), msg)

    def _stamp(self, t: float) -> Any:
        from builtin_interfaces.msg import Time

        sec = int(t // 1)
        return Time(sec=sec, nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)

    def record(self, obs: Any, commands: dict[str, Any]) -> None:
        """Write one agent step: the observation at obs.t and the commands sent then."""
        from airli_msgs.msg import GameStatus
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

        t = float(obs.t)
        ns = int(round(t * 1e9))
        stamp = self._stamp(t)
        for robot, r in obs.robots.items():
            js = JointState()
            js.header.stamp = stamp
            js.name = self._topics[robot]["joint_names"]
            js.position = [float(v) for v in r.q]
            js.velocity = [float(v) for v in r.dq]
            js.effort = [float(v) for v in r.tau]
            self.writer.write(self._topics[robot]["joint_states"], self._ser(js), ns, ns)
        ps = PoseStamped()
        ps.header.stamp = stamp
        ps.header.frame_id = "TableHome"
        ps.pose.position.x = float(obs.puck_pos_table[0])
        ps.pose.position.y = float(obs.puck_pos_table[1])
        import math

        ps.pose.orientation.z = math.sin(0.5 * float(obs.puck_pos_table[2]))
        ps.pose.orientation.w = math.cos(0.5 * float(obs.puck_pos_table[2]))
        self.writer.write(self._topics["iiwa_1"]["puck_pose"], self._ser(ps), ns, ns)
        for robot, cmd in commands.items():
            # stamped where the command starts (the tick plus the player's lead), as the
            # joint QP node stamps it
            t_start = t if cmd.t_start is None else float(cmd.t_start)
            jt = JointTrajectory()
            jt.header.stamp = self._stamp(t_start)
            jt.joint_names = self._topics[robot]["joint_names"]
            pt = JointTrajectoryPoint()
            pt.positions = [float(v) for v in cmd.q]
            pt.velocities = [float(v) for v in cmd.dq]
            dt = max(0.0, float(cmd.t_target) - t_start)
            pt.time_from_start.sec = int(dt)
            pt.time_from_start.nanosec = int(round((dt - int(dt)) * 1e9))
            jt.points = [pt]
            self.writer.write(self._topics[robot]["joint_command"], self._ser(jt), ns, ns)
        st = obs.status
        gs = GameStatus()
        gs.header.stamp = stamp
        gs.task = st.task
        gs.state = st.state
        gs.step = int(st.step)
        gs.score_ours = int(st.score["iiwa_1"])
        gs.score_theirs = int(st.score["iiwa_2"])
        gs.faults_ours = int(st.faults["iiwa_1"])
        gs.faults_theirs = int(st.faults["iiwa_2"])
        gs.penalty_ours = float(st.penalty["iiwa_1"])
        gs.penalty_theirs = float(st.penalty["iiwa_2"])
        gs.last_event = st.last_event or ""
        gs.success = bool(st.success)
        self.writer.write(self._topics["iiwa_1"]["game_status"], self._ser(gs), ns, ns)

    def close(self) -> Path:
        """Finish the file (summary and index)."""
        return self.writer.close()
