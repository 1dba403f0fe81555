<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS defaults for piezo_scanner's nodes (set through FASTRTPS_DEFAULT_PROFILES_FILE unless the
     user has set that variable). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <!-- Participant announcements every 0.5 s instead of 3 s. With one process per node, some pair of
       processes discovered each other only at the first periodic announcement: such a run waited about
       3 s for it before every scan (4.1-4.5 s wall for 0.1 s simulated; 1.6-1.8 s with 0.5 s).
       More initial announcements did not help. An announcement is one small packet per participant.
       Lease of 2 s instead of 20 s: a participant that dies without saying goodbye (SIGKILL) is dropped
       by the others after 2 s. Until then a reliable writer keeps waiting on the dead reader's
       acknowledgements, and the loop stalls behind its publish (20 s with the default lease). -->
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
  <!-- A reliable writer repairs a lost sample only when a heartbeat tells the reader what it missed;
       Fast DDS's default heartbeat period is 3 s. A reader starved of CPU (a recorder or collector on a
       loaded machine) overflows its shared-memory port during a scan, so every repair waited up to 3 s:
       longer than a node waits for acknowledgements at the end of a scan. 50 ms makes repairs quick; the
       heartbeat itself is a few bytes per writer. -->
  <data_writer profile_name="piezo_scanner_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
