<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant defaults for the node trials of the study (`experiment` through the nodes): the
  study runner points FASTRTPS_DEFAULT_PROFILES_FILE (and FASTDDS_DEFAULT_PROFILES_FILE) at this
  file for the nodes it starts, unless the user already set one.

  Why: a trial's four nodes start within a second of each other, and with Fast DDS's defaults
  (5 initial announcements 100 ms apart, then one every 3 s) the plant often did not see the
  controller's endpoints until the next periodic announcement: in 9 of 12 trials the plant waited
  3.2-3.9 s instead of 0.6 s before the first lock-step sample (benchmarks/lockstep_study.py,
  issue 12's note). Announcing 20 times 50 ms apart, then every 0.5 s, removed those waits: the 12
  trials of 2 s went from 40.9 s to 29.0 s. The traffic is a few hundred bytes per participant and
  announcement, on the loopback interface (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).

  The controller_state writer (the controller's, by its topic name) also sends its periodic
  heartbeat every 50 ms instead of every 3 s. At shutdown the controller waits until the recorder
  acknowledged its last samples (at most 0.5 s), and a reader acknowledges only in answer to a
  heartbeat: with the 3 s default the wait ran to its 0.5 s bound in 2 of 4 trials although the
  recorder had every message; with 50 ms it ended 0-14 ms after the last sample in 4 of 4
  (benchmarks/lockstep_study.py, 4 trials of 5 s, the controller log's "summary" to "stopping").
  The cost is one heartbeat message per reader every 50 ms.

  Only these timings are set here; everything else keeps rmw_fastrtps's defaults.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="rbf_controller_trial" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>20</count>
            <period><nanosec>50000000</nanosec></period>
          </initialAnnouncements>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="/controller_state">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
