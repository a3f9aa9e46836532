<?xml version="1.0" encoding="UTF-8" ?>
<!--
  manip_observer's default FastDDS participant profile (used when FASTRTPS_DEFAULT_PROFILES_FILE
  is not set). FastDDS announces a new participant 5 times, 100 ms apart, then every few
  seconds; nodes that start together on a busy 2-core machine often miss that first burst and
  found each other only 2-3.5 s late, so a recorder missed the run's first seconds. Thirty
  announcements over 3 s cover a loaded start-up. Everything else is FastDDS's default.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="manip_observer_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>30</count>
            <period><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
