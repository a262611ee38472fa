"""RIHS01 type hashes and DDS type names, against the values rosidl produces for Jazzy's definitions."""

from __future__ import annotations

import pytest

from estimator.io import rostypes
from estimator.io.messages import TYPESTORE

# The hashes rosidl's own pipeline gives for the Jazzy (and Rolling) definitions; std_msgs/String is
# the control that rmw_zenoh's design document shows.
ROSIDL_HASHES = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "geometry_msgs/msg/PoseStamped": "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "geometry_msgs/msg/PoseWithCovarianceStamped":
        "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "shape_msgs/msg/Plane": "RIHS01_dfbfe8314689c850615d4a727af017e9aa86c10e369a606c8c851ef8f16c58c8",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "builtin_interfaces/msg/Time": "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
    "std_msgs/msg/Header": "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
    "geometry_msgs/msg/TransformStamped": "RIHS01_0a241f87d04668d94099cbb5ba11691d5ad32c2f29682e4eb5653424bd275206",
}

# The exact text rosidl hashes for builtin_interfaces/msg/Time (322 bytes).
TIME_DESCRIPTION = (
    '{"type_description": {"type_name": "builtin_interfaces/msg/Time", "fields": [{"name": "sec", "type": '
    '{"type_id": 6, "capacity": 0, "string_capacity": 0, "nested_type_name": ""}}, {"name": "nanosec", "type": '
    '{"type_id": 7, "capacity": 0, "string_capacity": 0, "nested_type_name": ""}}]}, '
    '"referenced_type_descriptions": []}'
)


@pytest.mark.parametrize("typename", sorted(ROSIDL_HASHES))
def test_type_hashes_equal_rosidl(typename: str) -> None:
    assert rostypes.type_hash(typename) == ROSIDL_HASHES[typename]


def test_the_time_description_is_rosidls_text_byte_for_byte() -> None:
    text = rostypes.description_json("builtin_interfaces/msg/Time")
    assert text == TIME_DESCRIPTION
    assert len(text.encode("utf-8")) == 322


def test_referenced_types_come_sorted_and_complete() -> None:
    desc = rostypes.type_description("nav_msgs/msg/Odometry")
    names = [d["type_name"] for d in desc["referenced_type_descriptions"]]
    assert names == sorted(names)
    assert {"builtin_interfaces/msg/Time", "std_msgs/msg/Header", "geometry_msgs/msg/PoseWithCovariance",
            "geometry_msgs/msg/TwistWithCovariance", "geometry_msgs/msg/Vector3"} <= set(names)
    fields = {f["name"]: f["type"] for f in desc["type_description"]["fields"]}
    assert fields["child_frame_id"]["type_id"] == 17  # string
    pose_cov = next(d for d in desc["referenced_type_descriptions"]
                    if d["type_name"] == "geometry_msgs/msg/PoseWithCovariance")
    covariance = {f["name"]: f["type"] for f in pose_cov["fields"]}["covariance"]
    assert (covariance["type_id"], covariance["capacity"]) == (59, 36)  # double[36]


def test_every_type_of_the_store_agrees_with_rosbags_own_digest() -> None:
    # rosbags computes the same digest by its own code (it writes it into rosbag2 metadata): two
    # implementations of the rule, over every definition the typestore holds (arrays, bounded and
    # unbounded sequences, bounded strings, empty messages).
    names = sorted(TYPESTORE.fielddefs)
    assert len(names) > 100
    assert [rostypes.type_hash(n) for n in names] == [TYPESTORE.hash_rihs01(n) for n in names]


def test_dds_type_names_both_ways() -> None:
    assert rostypes.dds_type_name("geometry_msgs/msg/PoseWithCovarianceStamped") == \
        "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"
    for name in ROSIDL_HASHES:
        assert rostypes.ros_type_name(rostypes.dds_type_name(name)) == name
    for junk in ("std_msgs/msg/String", "std_msgs::msg::String", "a::b::dds_::C", "::msg::dds_::C_", "x"):
        assert rostypes.ros_type_name(junk) is None


def test_an_unknown_type_is_named() -> None:
    with pytest.raises(KeyError, match="my_msgs/msg/Thing"):
        rostypes.type_hash("my_msgs/msg/Thing")
