<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS defaults for piezo_scanner's nodes (set through FASTRTPS_DEFAULT_PROFILES_FILE unless the
     user has set that variable). A reliable writer repairs a lost sample only when a heartbeat tells the
     reader what it missed; Fast DDS's default heartbeat period is 3 s. A reader starved of CPU (a
     recorder or collector on a loaded machine) overflows its shared-memory port during a scan, so every
     repair waited up to 3 s: longer than a node waits for acknowledgements at the end of a scan.
     50 ms makes repairs quick; the heartbeat itself is a few bytes per writer. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="piezo_scanner_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
