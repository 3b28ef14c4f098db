<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of mvg_ros for graphs on one machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).

  Every mvg_ros entry point points FASTRTPS_DEFAULT_PROFILES_FILE here (mvg_ros/ros/dds.py) unless
  the user set FASTRTPS_DEFAULT_PROFILES_FILE or FASTDDS_DEFAULT_PROFILES_FILE, set the discovery
  range to anything but LOCALHOST, chose another RMW, or set MVG_ROS_FASTDDS_PROFILE=0.

  What it changes, and why (measured on KITTI excerpt_a, 1226x370, mvg-ros up with stereo_node in
  one process and mvg-ros run -live -rate 1 in another, README "Graph speed"):
  - Shared memory with a 128 MiB segment and 64 MiB messages. Fast DDS's default segment is
    512 KiB, so 0.45 MB images and 14.5 MB clouds went out as 64 KiB fragments; with best-effort
    inputs, one lost fragment loses the image: 29-36 of 51 disparities were recorded. With this
    profile a sample crosses in one piece: 48-51 of 51.
  - UDPv4 on 127.0.0.1 only, for participants that cannot use this machine's shared memory
    (another container, another user): no datagram can leave the machine.
  - No data sharing: Fast DDS uses it only for bounded types, and every big ROS message
    (Image, PointCloud2, DisparityImage) has unbounded sequences, so it would never engage.
  - History depth and memory policy stay as rclpy / rmw_fastrtps set them (the nodes' QoS
    parameters; PREALLOCATED_WITH_REALLOC): a profile can only change QoS left at SYSTEM_DEFAULT.
  In one process (mvg-ros run in lockstep, in-process nodes of run -live) Fast DDS delivers
  intra-process and no transport is used; the profile changes nothing there.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>mvg_ros_shm</transport_id>
        <type>SHM</type>
        <segment_size>134217728</segment_size>
        <maxMessageSize>67108864</maxMessageSize>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>mvg_ros_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="mvg_ros_localhost" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>mvg_ros_shm</transport_id>
          <transport_id>mvg_ros_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
    <data_writer profile_name="mvg_ros_writer" is_default_profile="true">
      <qos>
        <data_sharing>
          <kind>OFF</kind>
        </data_sharing>
      </qos>
    </data_writer>
    <data_reader profile_name="mvg_ros_reader" is_default_profile="true">
      <qos>
        <data_sharing>
          <kind>OFF</kind>
        </data_sharing>
      </qos>
    </data_reader>
  </profiles>
</dds>
