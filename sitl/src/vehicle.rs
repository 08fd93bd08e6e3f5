//! Kinematic multicopter: velocity and yaw-rate demands tracked through a first-order lag with
//! acceleration limits, ground contact, and a collision sphere.
//!
//! The body origin is the bottom of the landing gear (so a landed vehicle has `z = -ground`,
//! as PX4's local position reads about 0 on the pad); the collision sphere sits one radius
//! above it.

use nalgebra::Vector3;
use world::{Contact, World};

/// Standard gravity, m/s^2.
const GRAVITY_M_S2: f64 = 9.81;
/// A surface this far above the feet still counts as under them (the gear steps onto it):
/// more than a physics tick of the fastest descent.
pub const STEP_UP_M: f64 = 0.05;

/// Parameters of the vehicle model.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleParams {
    /// Time constant of the velocity lag, seconds.
    pub velocity_tau_s: f64,
    /// Time constant of the yaw-rate lag, seconds.
    pub yaw_rate_tau_s: f64,
    /// Horizontal acceleration limit, m/s^2.
    pub max_accel_xy_m_s2: f64,
    /// Vertical acceleration limit, m/s^2.
    pub max_accel_z_m_s2: f64,
    /// Yaw acceleration limit, rad/s^2.
    pub max_yaw_accel_rad_s2: f64,
    /// Radius of the collision sphere, metres (default sized for a 1 m-class quad).
    pub radius_m: f64,
    /// Touch-down speed above which ground contact is a crash, m/s.
    pub crash_speed_m_s: f64,
    /// Horizontal velocity-tracking error, m/s (1 sigma of a first-order Gauss-Markov
    /// process added to the demand; 0: ideal tracking). PX4 SIH tracks its velocity command
    /// on an estimate that is off by 0.2-0.4 m/s, so a client closing a position loop around
    /// it is left 0.2-0.4 m short (docs/px4.md); 0.25 reproduces that.
    pub hold_noise_m_s: f64,
    /// Correlation time of that error, seconds.
    pub hold_noise_tau_s: f64,
    /// Seed of that error.
    pub hold_noise_seed: u64,
    /// Horizontal speed limit, m/s (PX4's MPC_XY_VEL_MAX: 12 by default); faster demands are
    /// scaled down to it.
    pub max_speed_xy_m_s: f64,
    /// Latency between a demand and the airframe acting on it, seconds (0: none). Stands for
    /// the whole loop's delay, sensing to thrust, as a delay line on the demand.
    pub command_delay_s: f64,
}

impl Default for VehicleParams {
    fn default() -> Self {
        Self {
            velocity_tau_s: 0.4,
            yaw_rate_tau_s: 0.2,
            max_accel_xy_m_s2: 3.0,
            max_accel_z_m_s2: 2.5,
            max_yaw_accel_rad_s2: 6.0,
            radius_m: 0.4,
            crash_speed_m_s: 2.0,
            hold_noise_m_s: 0.0,
            hold_noise_tau_s: 5.0,
            hold_noise_seed: 1,
            max_speed_xy_m_s: 12.0,
            command_delay_s: 0.0,
        }
    }
}

/// What the flight controller asks of the airframe this step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Actuation {
    /// Motors off: the vehicle falls if airborne.
    MotorsOff,
    /// Motors on, tracking a velocity (NED, m/s) and a yaw rate (rad/s).
    Track {
        /// Demanded velocity, local NED, m/s.
        vel_ned_m_s: Vector3<f64>,
        /// Demanded yaw rate, rad/s.
        yaw_rate_rad_s: f64,
    },
}

/// True kinematic state of the vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleState {
    /// Body origin in local NED, metres.
    pub pos_ned_m: Vector3<f64>,
    /// Velocity in local NED, m/s.
    pub vel_ned_m_s: Vector3<f64>,
    /// Acceleration applied in the last step, local NED, m/s^2.
    pub accel_ned_m_s2: Vector3<f64>,
    /// Heading, radians in (-pi, pi], clockwise from north.
    pub yaw_rad: f64,
    /// Yaw rate, rad/s.
    pub yaw_rate_rad_s: f64,
    /// True while resting on the floor or a platform.
    pub on_ground: bool,
}

/// Outcome of one model step.
#[derive(Debug, Clone, PartialEq)]
pub enum StepEvent {
    /// Nothing notable.
    None,
    /// The vehicle touched down gently this step.
    TouchedDown,
    /// The vehicle left the ground this step.
    LiftedOff,
    /// The vehicle hit something.
    Crashed(CrashCause),
}

/// What the vehicle hit.
#[derive(Debug, Clone, PartialEq)]
pub enum CrashCause {
    /// Its sphere intersected the named box.
    Box(String),
    /// It hit the ground at the given vertical speed, m/s.
    Ground {
        /// Downward speed at impact, m/s.
        speed_m_s: f64,
    },
}

impl std::fmt::Display for CrashCause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CrashCause::Box(name) => write!(f, "collision with {name}"),
            CrashCause::Ground { speed_m_s } => write!(f, "ground impact at {speed_m_s:.1} m/s"),
        }
    }
}

/// The kinematic vehicle: parameters plus state.
#[derive(Debug, Clone)]
pub struct Vehicle {
    /// Model parameters.
    pub params: VehicleParams,
    /// Current true state.
    pub state: VehicleState,
    /// The velocity-tracking error now, north and east, m/s.
    tracking_error_m_s: [f64; 2],
    rng: world::rng::Rng,
    /// Demands waiting out `command_delay_s`: (model time they were given, velocity, yaw rate).
    delayed: std::collections::VecDeque<(f64, Vector3<f64>, f64)>,
    /// Model time, seconds.
    t_s: f64,
}

/// Wraps an angle into (-pi, pi].
pub(crate) fn wrap_pi(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

impl Vehicle {
    /// A vehicle resting on the topmost surface at `(north_m, east_m)` with heading `yaw_rad`.
    pub fn on_ground(
        params: VehicleParams,
        world: &World,
        north_m: f64,
        east_m: f64,
        yaw_rad: f64,
    ) -> Self {
        let ground = world.ground_height_m(north_m, east_m);
        Self::on_surface(params, ground, north_m, east_m, yaw_rad)
    }

    /// A vehicle resting at `ground` metres up at `(north_m, east_m)`, heading `yaw_rad`.
    pub fn on_surface(
        params: VehicleParams,
        ground: f64,
        north_m: f64,
        east_m: f64,
        yaw_rad: f64,
    ) -> Self {
        let rng = world::rng::Rng::new(params.hold_noise_seed);
        Self {
            tracking_error_m_s: [0.0; 2],
            rng,
            // 0.2 s of 2.5 ms physics ticks: no allocation in flight for delays up to that.
            delayed: std::collections::VecDeque::with_capacity(80),
            t_s: 0.0,
            params,
            state: VehicleState {
                pos_ned_m: Vector3::new(north_m, east_m, -ground),
                vel_ned_m_s: Vector3::zeros(),
                accel_ned_m_s2: Vector3::zeros(),
                yaw_rad: wrap_pi(yaw_rad),
                yaw_rate_rad_s: 0.0,
                on_ground: true,
            },
        }
    }

    /// The demand the airframe acts on now: the newest one at least `command_delay_s` old
    /// (the oldest one held, until then). Motors off acts at once and clears the line.
    fn delay(&mut self, actuation: Actuation) -> Actuation {
        let Actuation::Track {
            vel_ned_m_s,
            yaw_rate_rad_s,
        } = actuation
        else {
            self.delayed.clear();
            return actuation;
        };
        if self.params.command_delay_s <= 0.0 {
            return actuation;
        }
        self.delayed
            .push_back((self.t_s, vel_ned_m_s, yaw_rate_rad_s));
        let due = self.t_s - self.params.command_delay_s;
        while self.delayed.len() > 1 && self.delayed[1].0 <= due + 1e-12 {
            self.delayed.pop_front();
        }
        let (_, v, y) = self.delayed[0];
        Actuation::Track {
            vel_ned_m_s: v,
            yaw_rate_rad_s: y,
        }
    }

    /// The velocity-tracking error now, north and east, m/s: the true velocity is the demand
    /// plus it.
    pub fn tracking_error_m_s(&self) -> [f64; 2] {
        self.tracking_error_m_s
    }

    /// Centre of the collision sphere, local NED.
    pub fn sphere_centre_ned_m(&self) -> Vector3<f64> {
        self.state.pos_ned_m - Vector3::new(0.0, 0.0, self.params.radius_m)
    }

    /// Advances the model by `dt_s` seconds under `actuation`.
    pub fn step(&mut self, world: &World, actuation: Actuation, dt_s: f64) -> StepEvent {
        self.t_s += dt_s;
        let actuation = self.delay(actuation);
        let p = &self.params;
        let s = &mut self.state;
        let (accel, yaw_accel) = match actuation {
            Actuation::MotorsOff => {
                let a = if s.on_ground {
                    Vector3::zeros()
                } else {
                    Vector3::new(0.0, 0.0, GRAVITY_M_S2)
                };
                (a, -s.yaw_rate_rad_s / dt_s.max(1e-6))
            }
            Actuation::Track {
                vel_ned_m_s,
                yaw_rate_rad_s,
            } => {
                let mut demand = vel_ned_m_s;
                let sxy = demand.x.hypot(demand.y);
                if sxy > p.max_speed_xy_m_s {
                    let k = p.max_speed_xy_m_s / sxy;
                    demand.x *= k;
                    demand.y *= k;
                }
                if p.hold_noise_m_s > 0.0 && !s.on_ground {
                    for e in &mut self.tracking_error_m_s {
                        *e = self
                            .rng
                            .gauss_markov(*e, p.hold_noise_m_s, p.hold_noise_tau_s, dt_s);
                    }
                    demand.x += self.tracking_error_m_s[0];
                    demand.y += self.tracking_error_m_s[1];
                }
                let mut a = (demand - s.vel_ned_m_s) / p.velocity_tau_s;
                let axy = (a.x * a.x + a.y * a.y).sqrt();
                if axy > p.max_accel_xy_m_s2 {
                    let k = p.max_accel_xy_m_s2 / axy;
                    a.x *= k;
                    a.y *= k;
                }
                a.z = a.z.clamp(-p.max_accel_z_m_s2, p.max_accel_z_m_s2);
                let ya = ((yaw_rate_rad_s - s.yaw_rate_rad_s) / p.yaw_rate_tau_s)
                    .clamp(-p.max_yaw_accel_rad_s2, p.max_yaw_accel_rad_s2);
                (a, ya)
            }
        };
        let was_on_ground = s.on_ground;
        s.accel_ned_m_s2 = accel;
        s.vel_ned_m_s += accel * dt_s;
        s.yaw_rate_rad_s += yaw_accel * dt_s;
        if matches!(actuation, Actuation::MotorsOff) && s.on_ground {
            s.yaw_rate_rad_s = 0.0;
        }
        // On the ground the vehicle only moves if it climbs.
        if s.on_ground && s.vel_ned_m_s.z >= 0.0 {
            s.vel_ned_m_s = Vector3::zeros();
            s.yaw_rate_rad_s = 0.0;
            return StepEvent::None;
        }
        s.pos_ned_m += s.vel_ned_m_s * dt_s;
        s.yaw_rad = wrap_pi(s.yaw_rad + s.yaw_rate_rad_s * dt_s);

        // The first surface under the feet (a few cm of step-up allowed, so a descent onto a
        // platform lands on it): under a beam or a table that is the floor.
        let ground_ned_z =
            -world.surface_below_m(s.pos_ned_m.x, s.pos_ned_m.y, -s.pos_ned_m.z + STEP_UP_M);
        let mut event = StepEvent::None;
        if s.pos_ned_m.z >= ground_ned_z {
            let impact = s.vel_ned_m_s.z;
            s.pos_ned_m.z = ground_ned_z;
            s.vel_ned_m_s = Vector3::zeros();
            s.yaw_rate_rad_s = 0.0;
            s.on_ground = true;
            if impact > p.crash_speed_m_s {
                return StepEvent::Crashed(CrashCause::Ground { speed_m_s: impact });
            }
            if !was_on_ground {
                event = StepEvent::TouchedDown;
            }
        } else {
            s.on_ground = false;
            if was_on_ground {
                event = StepEvent::LiftedOff;
            }
        }
        if let Some(Contact::Box(name)) =
            world.sphere_contact(&self.sphere_centre_ned_m(), p.radius_m)
        {
            return StepEvent::Crashed(CrashCause::Box(name));
        }
        event
    }

    /// Roll and pitch (radians) a multicopter would hold to produce the last acceleration.
    pub fn tilt_rad(&self) -> (f64, f64) {
        let s = &self.state;
        let (sy, cy) = s.yaw_rad.sin_cos();
        // Horizontal acceleration in the heading-aligned frame.
        let a_fwd = cy * s.accel_ned_m_s2.x + sy * s.accel_ned_m_s2.y;
        let a_right = -sy * s.accel_ned_m_s2.x + cy * s.accel_ned_m_s2.y;
        let thrust_z = GRAVITY_M_S2 - s.accel_ned_m_s2.z.min(GRAVITY_M_S2 - 0.1);
        let pitch = -(a_fwd / thrust_z).atan();
        let roll = (a_right / thrust_z).atan();
        if s.on_ground {
            (0.0, 0.0)
        } else {
            (roll, pitch)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn open_world() -> World {
        World::from_toml(
            "name = \"open\"\nfloor_height_m = 0.0\n[[starts]]\nname = \"s\"\npos_m = [0.0, 0.0]\n",
        )
        .expect("map")
    }

    #[test]
    fn velocity_lag_has_momentum() {
        let w = open_world();
        let mut v = Vehicle::on_ground(VehicleParams::default(), &w, 0.0, 0.0, 0.0);
        let dt = 0.004;
        let up = Actuation::Track {
            vel_ned_m_s: Vector3::new(0.0, 0.0, -1.0),
            yaw_rate_rad_s: 0.0,
        };
        for _ in 0..500 {
            v.step(&w, up, dt);
        }
        assert!(!v.state.on_ground);
        let fwd = Actuation::Track {
            vel_ned_m_s: Vector3::new(2.0, 0.0, 0.0),
            yaw_rate_rad_s: 0.0,
        };
        // After one time constant the velocity has not reached the demand.
        for _ in 0..100 {
            v.step(&w, fwd, dt);
        }
        assert!(v.state.vel_ned_m_s.x > 0.5 && v.state.vel_ned_m_s.x < 1.6);
        for _ in 0..1000 {
            v.step(&w, fwd, dt);
        }
        assert!((v.state.vel_ned_m_s.x - 2.0).abs() < 0.05);
        // Commanding a stop: the vehicle keeps travelling while it decelerates.
        let x0 = v.state.pos_ned_m.x;
        let stop = Actuation::Track {
            vel_ned_m_s: Vector3::zeros(),
            yaw_rate_rad_s: 0.0,
        };
        for _ in 0..1000 {
            v.step(&w, stop, dt);
        }
        assert!(v.state.pos_ned_m.x - x0 > 0.5);
    }

    #[test]
    fn a_delayed_demand_acts_late_and_a_speed_limit_caps_it() {
        let w = open_world();
        let params = VehicleParams {
            command_delay_s: 0.1,
            max_speed_xy_m_s: 0.5,
            ..VehicleParams::default()
        };
        let mut v = Vehicle::on_ground(params, &w, 0.0, 0.0, 0.0);
        v.state.pos_ned_m.z = -1.5;
        v.state.on_ground = false;
        let (dt, track) = (0.0025, |x: f64| Actuation::Track {
            vel_ned_m_s: Vector3::new(x, 0.0, 0.0),
            yaw_rate_rad_s: 0.0,
        });
        for _ in 0..40 {
            v.step(&w, track(0.0), dt);
        }
        // 0.095 s after a step to 2 m/s the airframe still acts on the old demand ...
        for _ in 0..38 {
            v.step(&w, track(2.0), dt);
        }
        assert!(
            v.state.vel_ned_m_s.x.abs() < 1e-9,
            "{}",
            v.state.vel_ned_m_s.x
        );
        // ... then it moves, and never faster than its limit.
        for _ in 0..2000 {
            v.step(&w, track(2.0), dt);
        }
        assert!(
            (v.state.vel_ned_m_s.x - 0.5).abs() < 0.01,
            "{}",
            v.state.vel_ned_m_s.x
        );
    }

    #[test]
    fn falling_hits_ground_as_crash() {
        let w = open_world();
        let mut v = Vehicle::on_ground(VehicleParams::default(), &w, 0.0, 0.0, 0.0);
        v.state.pos_ned_m.z = -3.0;
        v.state.on_ground = false;
        let mut crashed = false;
        for _ in 0..2000 {
            if let StepEvent::Crashed(CrashCause::Ground { .. }) =
                v.step(&w, Actuation::MotorsOff, 0.004)
            {
                crashed = true;
                break;
            }
        }
        assert!(crashed);
    }

    #[test]
    fn wrap_pi_stays_in_range() {
        for k in -20..20 {
            let a = wrap_pi(f64::from(k) * 1.3);
            assert!(a > -std::f64::consts::PI - 1e-12 && a <= std::f64::consts::PI + 1e-12);
        }
    }
}
