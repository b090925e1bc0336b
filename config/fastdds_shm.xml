<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for CosFly: a shared-memory segment large enough for a 640x360 rgb8
     frame (691,200 bytes) so best-effort camera topics are not fragmented over UDP between
     processes on one machine. Builtin transports stay enabled for discovery and UDP. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>cosfly_shm</transport_id>
      <type>SHM</type>
      <segment_size>10485760</segment_size>
      <maxMessageSize>10485760</maxMessageSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="cosfly_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>cosfly_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>true</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
