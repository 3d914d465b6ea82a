# fts-guidance service config: one file for the whole fleet; each process picks --vehicle ID.
# Units: m, s, m/s, Hz. Fleet frame: north, east, down from fleet.origin (flat earth, guidance.geo).
# docs/service.md describes every section.
schema_version: 1

fleet:
  name: demo                       # Zenoh key chunk: fts/demo/state/<id>, goal/<id>, status/<id>
  origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
  geofence: {north_min_m: -600, north_max_m: 600, east_min_m: -600, east_max_m: 600,
             margin_m: 5.0, breach_action: return}   # on the position too: return | hold
  strict_goal_spacing: false       # Assumption 3 (goals >= 2 R_c apart): warn; true: refuse

vehicles:                          # origin_offset_m: null -> from GPS_GLOBAL_ORIGIN / HOME_POSITION
  - {id: v0, altitude_m: 20.0, goal_m: [250.0, 0.0], origin_offset_m: null}
  - {id: v1, altitude_m: 25.0, goal_m: [0.0, 250.0], origin_offset_m: null}
  - {id: v2, altitude_m: 30.0, goal_m: [-250.0, 0.0], origin_offset_m: null}
  - {id: v3, altitude_m: 35.0, goal_m: [0.0, -250.0], origin_offset_m: [0.0, 0.0, 0.0]}

zenoh:
  connect: []                      # e.g. [tcp/127.0.0.1:7447]; --zenoh overrides
  listen: []                       # none: loopback only (tcp/127.0.0.1:0); other hosts need an address
  multicast_scouting: false
  profile: insecure-loopback       # or fleet-tls: mTLS + the router's access control (docs/security.md)
  config_file: ""                  # a Zenoh JSON5 file merged under these settings ("": none)
  keys_dir: ""                     # fleet-tls: the directory fts-keys wrote

rates:
  setpoint_hz: 25.0                # streamer re-send rate (PX4 wants > 2 Hz)
  heartbeat_hz: 1.0
  position_hz: 0.0                 # LOCAL_POSITION_NED requested; 0: law.control_rate_hz

timeouts:                          # boot waits fit a real autopilot (ArduCopter SITL: origin ~28 s)
  heartbeat_s: 30.0
  origin_s: 60.0                   # EKF origin (GPS_GLOBAL_ORIGIN requested)
  first_sample_s: 90.0             # first LOCAL_POSITION_NED (ArduCopter SITL: ~45 s)
  progress_s: 15.0                 # past a boot timeout: wait on while the autopilot progresses
  boot_max_s: 300.0                # ... but never longer than this
  sample_s: 0.5                    # no position sample for this long: brake and report
  command_stale_s: 0.25            # streamer: command older than this -> zero-velocity setpoint
  engage_stream_s: 1.2             # stream before OFFBOARD (PX4 needs > 1 s)
  mode_ack_s: 3.0
  link_lost_s: 3.0

altitude: {gain_per_s: 1.0, max_speed_mps: 2.0}

neighbours:                        # staleness rule, docs/service.md
  stale_s: 0.3
  hold_s: 2.0
  forget_s: 60.0
  max_speed_mps: 20.0
  latency_s: 0.05                  # eps_s must cover injected error + latency x max speed
  clock_skew_s: 1.0                # gates on receipt (docs/service.md, "Neighbour gates")
  speed_margin_mps: 2.0
  jump_slack_m: 5.0
  max_rate_hz: 200.0
  max_bodies: 256

sensing: {model: uniform, pos_bound_m: 2.0, vel_bound_mps: 2.0, seed: 0}

records: {dir: runs/service, flush_hz: 1.0}

# the latest accepted goal, kept across a restart (docs/service.md, "Goals across a restart");
# "" keeps nothing. Give each fleet its own directory (e.g. runs/state).
state: {dir: ""}

link:
  type_mask: auto                  # auto: 1031 (vel + accel); ArduCopter < 4.1: 3527 (vel only)
  ardupilot_hold_mode: brake       # brake | loiter (loiter only with rc_present), on shutdown
  rc_present: false                # an RC transmitter is bound (ArduCopter LOITER needs it)

envelope:                          # last stage before the MAVLink write (docs/service.md)
  speed_mps: 0.0                   # horizontal speed bound; 0: law.velocity_max + |law.w_av|
  accel_mps2: 0.0                  # 0: law.accel_max
  band_m: 5.0                      # outside altitude +- band_m: no vertical motion further out

position_gate: {enabled: true, speed_margin_mps: 2.0, slack_m: 5.0, unreliable_s: 0.3}

failsafe:
  offboard_loss: set_hold          # PX4 COM_OBL_RC_ACT Return/Terminate/Disarm: set_hold | refuse | accept
  param_s: 3.0

mavlink:
  signing_key_file: ""             # MAVLink 2 signing secret (64 hex digits); "": unsigned

law:                               # guidance.params.LawParams; on a real autopilot w_av ~ 0 (docs/spec.md section 12)
  w_av: [0.0, 0.0]
  delta_w: 0.5
