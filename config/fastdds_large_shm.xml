<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile for a PUBLISHER of large images on the same host as matcher_node:
       FASTRTPS_DEFAULT_PROFILES_FILE=config/fastdds_large_shm.xml <camera driver>
     Fast DDS's default shared-memory segment is 512 KB, so a 640x480 rgb8 image (900 KB) goes over
     UDP in fragments, which best-effort readers lose under load. With a 16 MB segment it goes through
     shared memory: measured here, best effort then received 300 + 300 of 300 + 300 at 30 Hz (the
     segment is the writer's; setting this on the subscriber alone changed nothing). matcher_node
     subscribes reliable by default and needs none of this. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_16mb</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="stfm_large_shm" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_16mb</transport_id>
        <transport_id>udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
