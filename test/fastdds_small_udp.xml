<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS over UDP alone, with the smallest socket buffers a UDP transport accepts (its
     buffers must hold one 65,500-byte message): what a stopped reader can have buffered for it
     is then some hundred datagrams whatever the host's net.core.rmem_default, where shared
     memory or a host tuned for DDS would buffer all of a stall. The tests of a recorder that
     falls behind run every node with this profile (FASTRTPS_DEFAULT_PROFILES_FILE). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>small_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>65536</sendBufferSize>
      <receiveBufferSize>65536</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="small_udp_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>small_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
