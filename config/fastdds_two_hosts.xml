<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of piezo_scanner's nodes on two network hosts (docs/two_hosts.md): UDPv4 only
     (no shared memory), discovery by unicast initial peers (no multicast), and the timing settings
     of config/fastdds_profile.xml (participant lease 2 s, announcements every 0.5 s, writer
     heartbeat 50 ms), which the lock-step loop relies on.

     Each host sets, before starting its nodes:
       FASTRTPS_DEFAULT_PROFILES_FILE=config/fastdds_two_hosts.xml (an absolute path)
       PIEZO_SCANNER_DDS_ADDRESS=<this host's address on the link to the peer>
       PIEZO_SCANNER_DDS_PEER=<the peer host's address>
       ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT (rmw_fastrtps then leaves transports and
         discovery to this profile; LOCALHOST replaces the transports, SUBNET adds the multicast
         group 239.255.0.1 to the initial peers)
     Fast DDS 2.14 expands ${NAME} in element text from the environment; an unset variable makes
     the profile fail to load (an error naming the variable). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <!-- One UDPv4 transport bound to the link's interface. maxInitialPeersRange: an initial peer
         without a port is tried on the metatraffic ports of participants 0..7 of its host (one
         participant per node process, plus tools such as the ros2 CLI). -->
    <transport_descriptor>
      <transport_id>piezo_scanner_udpv4</transport_id>
      <type>UDPv4</type>
      <maxInitialPeersRange>8</maxInitialPeersRange>
      <interfaceWhiteList>
        <address>${PIEZO_SCANNER_DDS_ADDRESS}</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="piezo_scanner_two_hosts_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>piezo_scanner_udpv4</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>2</sec><nanosec>0</nanosec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>
        <avoid_builtin_multicast>true</avoid_builtin_multicast>
        <!-- A unicast metatraffic locator and no multicast one: Fast DDS opens no multicast
             listener. Port 0: the well-known port of the participant (7410 + 250 domain + 2 id). -->
        <metatrafficUnicastLocatorList>
          <locator><udpv4><address>${PIEZO_SCANNER_DDS_ADDRESS}</address></udpv4></locator>
        </metatrafficUnicastLocatorList>
        <!-- Announcements go to the peer host and to this host's own address (the other node
             processes of this host). -->
        <initialPeersList>
          <locator><udpv4><address>${PIEZO_SCANNER_DDS_PEER}</address></udpv4></locator>
          <locator><udpv4><address>${PIEZO_SCANNER_DDS_ADDRESS}</address></udpv4></locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>

  <!-- Reliable writers repair a lost sample at the next heartbeat: 50 ms instead of 3 s. -->
  <data_writer profile_name="piezo_scanner_two_hosts_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
