<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS as it comes, but announcing each participant every 0.25 s instead of every 3 s:
     with localhost-only discovery (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, as the tests run)
     a participant that joins a graph of three or more was matched 0-3 s later, waiting for the
     next announcement (2 of 6 tries took 2.8-3.1 s; with this profile all 6 took at most
     0.2 s). And each data writer's heartbeat every 0.1 s instead of 3 s: a sim holds its first
     observation until it is acknowledged, and a reader that matched a moment after it was sent
     got it at the next heartbeat (a 3,000-step launch 10.4-13.6 s, with this 6.2-6.6 s). The
     test suite runs every process with it (test/conftest.py), unless
     FASTRTPS_DEFAULT_PROFILES_FILE is set already: the tests of a recorder that falls behind
     keep fastdds_small_udp.xml and Fast DDS's defaults, which their losses were measured with. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="quick_discovery_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseAnnouncement><sec>0</sec><nanosec>250000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="quick_repair_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
