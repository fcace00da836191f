"""The packaged Fast DDS profile: chosen only when the user chose none, and a valid profile."""

import xml.etree.ElementTree as ET

from salsa_ros.dds_profile import LARGE_DATA_PROFILE, use_large_data_profile

NS = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def test_profile_is_set_when_the_user_chose_none():
    env = {}
    assert use_large_data_profile(env) == LARGE_DATA_PROFILE
    assert env == {"FASTRTPS_DEFAULT_PROFILES_FILE": str(LARGE_DATA_PROFILE)}


def test_a_user_profile_or_another_rmw_is_left_alone():
    for env in ({"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"}, {"FASTDDS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"},
                {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}):
        before = dict(env)
        assert use_large_data_profile(env) is None
        assert env == before


def test_profile_carries_a_cloud_through_shared_memory_and_keeps_udp():
    root = ET.parse(LARGE_DATA_PROFILE).getroot()
    transports = {d.findtext("p:transport_id", namespaces=NS): d for d in root.iterfind("p:transport_descriptors/p:transport_descriptor", NS)}
    kinds = {d.findtext("p:type", namespaces=NS) for d in transports.values()}
    assert kinds == {"SHM", "UDPv4"}
    shm = next(d for d in transports.values() if d.findtext("p:type", namespaces=NS) == "SHM")
    assert int(shm.findtext("p:segment_size", namespaces=NS)) >= 4 * 1024 * 1024  # a 128-beam cloud is ~2.6 MB
    participant = root.find("p:participant", NS)
    assert participant.get("is_default_profile") == "true"
    used = [t.text for t in participant.iterfind("p:rtps/p:userTransports/p:transport_id", NS)]
    assert sorted(used) == sorted(transports)
    assert participant.findtext("p:rtps/p:useBuiltinTransports", namespaces=NS) == "false"
