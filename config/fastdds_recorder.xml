<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile of the `recorder` executable: it points FASTRTPS_DEFAULT_PROFILES_FILE
  (and FASTDDS_DEFAULT_PROFILES_FILE) at this file for itself, unless one is set already.

  Why: while the recorder's process is stopped (SIGSTOP, starved of CPU, its vCPU taken by the
  host), every message sent to it waits in its shared-memory port. With Fast DDS's defaults:
  - the port holds 512 messages. A 500 Hz loop's joint_states, joint_pwm_cmd and controller_state
    bring about 1,500 a second, so it overflowed after about 170 steps (0.34 s) and what came
    next was dropped;
  - a port whose reader has not moved for 1 s is declared unhealthy by its writers, who then drop
    it: everything sent during the rest of a stall of 1-2 s or more was lost.
  A reliable writer resends a dropped message only if its history still has it, and joint_pwm_cmd
  keeps 10 (20 ms): those commands were lost. With the defaults two 2 s stalls of a 100 Hz loop lost
  382 of the 400 commands sent during them, with this file none (test/test_recorder.py; the stall
  section of benchmarks/recorder_faults.py gives the loss per stall length).
  Here the port holds 8192 messages (over 5 s of that loop) and is declared unhealthy after 10 s,
  so a stall is bounded by the writers' own shared-memory buffers instead (doc/nodes.md, recorder).
  The port is created by its reader with the reader's settings: this file changes the recorder's
  port alone, every other node keeps its own.

  The transports are Fast DDS's built-in pair (shared memory, then UDPv4) with that port. With
  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST rmw_fastrtps adds its own shared-memory and UDPv4
  transports after these: the ports are created by the first, so with these settings, and the
  second UDPv4 transport costs one more socket.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>rbf_controller_recorder_shm</transport_id>
      <type>SHM</type>
      <port_queue_capacity>8192</port_queue_capacity>
      <healthy_check_timeout_ms>10000</healthy_check_timeout_ms>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>rbf_controller_recorder_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="rbf_controller_recorder" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>rbf_controller_recorder_shm</transport_id>
        <transport_id>rbf_controller_recorder_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
