<?xml version="1.0" encoding="UTF-8" ?>
<!-- piezo_scanner's Fast DDS profile with data-sharing delivery (PIEZO_SCANNER_TRANSPORT=data_sharing,
     or the transport option of `piezo-scanner run`; docs/protocol.md, "Transports"). It needs
     RMW_FASTRTPS_USE_QOS_FROM_XML=1, which the package sets with it: without that variable
     rmw_fastrtps turns data sharing off for every endpoint it makes.
     The participant and the writers' heartbeat are those of fastdds_profile.xml (see there why). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="piezo_scanner_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>2</sec><nanosec>0</nanosec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <!-- Data sharing: a writer on the same host hands its readers the sample in a shared-memory pool
       of its own instead of copying it through the shared-memory transport. Fast DDS uses it where
       both ends allow it and the type is bounded (DriveCommand, Measurement, /clock); other topics
       and readers that do not allow it (ros2 topic echo, any process without this profile) get
       the transport as before. The pool holds max_samples samples: a keep-all writer whose
       readers have not acknowledged that many waits, as it does without data sharing at Fast
       DDS's default of 5000. 20,000 is 1 s of the loop at 20 kHz, a few MB a writer.
       The memory policy and the publication mode are what rmw_fastrtps sets when it does not read
       them from this file. -->
  <data_writer profile_name="piezo_scanner_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
    <qos>
      <publishMode><kind>SYNCHRONOUS</kind></publishMode>
      <data_sharing><kind>AUTOMATIC</kind></data_sharing>
    </qos>
    <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    <topic>
      <resourceLimitsQos>
        <max_samples>20000</max_samples>
        <max_instances>1</max_instances>
        <max_samples_per_instance>20000</max_samples_per_instance>
        <allocated_samples>100</allocated_samples>
      </resourceLimitsQos>
    </topic>
  </data_writer>
  <data_reader profile_name="piezo_scanner_reader" is_default_profile="true">
    <qos>
      <data_sharing><kind>AUTOMATIC</kind></data_sharing>
    </qos>
    <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
  </data_reader>
</profiles>
