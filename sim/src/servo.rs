//! A Dynamixel in position mode, as the simulator drives it.
//!
//! The servo's controller turns the position error into a PWM duty `d` in [-1, 1]
//! (MX-64: PID on ticks, Kp = P/8, Ki = I * 1000/2048, Kd = D * 4/1000, 1023 counts of
//! output = full duty; AX-12: compliance margin/slope). The DC motor behind the gears
//! then gives the output torque
//!
//! ```text
//! tau = k * (d * w0 - w),   k = tau_stall / w0,   |tau| <= tau_stall
//! ```
//!
//! i.e. the torque available falls linearly from stall torque at rest to zero at the
//! no-load speed `w0`, and a shaft driven faster than `w0` is braked by back-EMF. This
//! is exactly a rapier velocity motor with `target_vel = d * w0`, `damping = k`,
//! `max_force = tau_stall` and `MotorModel::ForceBased`, which rapier solves
//! implicitly (stable for any gain at our time steps).
//!
//! The controller sees the encoder (quantised to ticks), not the true angle, and the
//! goal it receives is quantised to ticks and clamped to its angle limits.

use marta_config::config::{JointConfig, ServoGains};

/// Passive damping of an unpowered servo's gear train, N m s/rad (estimate).
pub const TORQUE_OFF_DAMPING: f64 = 0.05;
/// Back-drive friction torque of an unpowered servo, N m (estimate).
pub const TORQUE_OFF_FRICTION_NM: f64 = 0.2;
/// PWM counts of full duty in the MX-series PID output.
const FULL_DUTY_COUNTS: f64 = 1023.0;

/// What the MX-64's D register acts on, and over what interval: the firmware does not say
/// (README "What a deployer needs"), so both readings are modelled. The default is the
/// e-manual's textbook PID: the derivative of the position error over each physics step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DTermReading {
    /// Differentiate the measured position (`-d(position)/dt`: a goal step does not kick
    /// it) instead of the error.
    pub on_position: bool,
    /// Physics steps between the controller's derivative samples (held in between), >= 1.
    pub interval_steps: u32,
}

impl Default for DTermReading {
    fn default() -> Self {
        DTermReading {
            on_position: false,
            interval_steps: 1,
        }
    }
}

/// Motor command for one physics step: what the rapier motor is set to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorCommand {
    /// Target velocity, rad/s.
    pub target_vel: f64,
    /// Damping (ForceBased), N m s/rad.
    pub damping: f64,
    /// Torque bound, N m.
    pub max_torque: f64,
}

/// One simulated servo.
#[derive(Debug, Clone)]
pub struct Servo {
    joint: JointConfig,
    /// Goal position, ticks (as the servo holds it in its register).
    goal_ticks: u32,
    /// Torque enabled.
    pub torque_on: bool,
    /// Fraction of the stall torque allowed (torque limit register / 1023).
    pub torque_limit: f64,
    /// Multiplies the stall torque (1 = datasheet; thesis EXP-02..04 "unlimited torque"
    /// uses a large factor).
    pub torque_scale: f64,
    /// Multiplies the no-load speed (1 = datasheet; the domain randomisation's draw).
    pub speed_scale: f64,
    /// Multiplies the controller's output before its saturation, i.e. every PID gain
    /// (an AX-12's 1 / compliance slope) (1 = the registers'; the domain randomisation's
    /// draw).
    pub gain_scale: f64,
    /// What the D register acts on ([`DTermReading`]).
    pub d_reading: DTermReading,
    integral: f64,
    /// The differentiated signal at the last derivative sample, ticks.
    prev_error: f64,
    /// The derivative in force, ticks/s, and the steps since it was sampled.
    d_held: f64,
    d_age: u32,
    d_primed: bool,
}

impl Servo {
    /// A servo for a joint, torque off, goal at the joint's neutral angle.
    pub fn new(joint: &JointConfig) -> Self {
        Servo {
            joint: joint.clone(),
            goal_ticks: joint.rad_to_ticks(joint.neutral_rad),
            torque_on: false,
            torque_limit: 1.0,
            torque_scale: 1.0,
            speed_scale: 1.0,
            gain_scale: 1.0,
            d_reading: DTermReading::default(),
            integral: 0.0,
            prev_error: 0.0,
            d_held: 0.0,
            d_age: 0,
            d_primed: false,
        }
    }

    /// The joint this servo drives.
    pub fn joint(&self) -> &JointConfig {
        &self.joint
    }

    /// Set the goal (rad): quantised to ticks and clamped to the angle limits, as the
    /// servo's firmware does with its CW/CCW angle limit registers.
    pub fn set_goal_rad(&mut self, goal: f64) {
        let g = if goal.is_finite() {
            goal.clamp(self.joint.min_rad, self.joint.max_rad)
        } else {
            return;
        };
        self.goal_ticks = self.joint.rad_to_ticks(g);
    }

    /// The goal the servo holds, rad (quantised).
    pub fn goal_rad(&self) -> f64 {
        self.joint.ticks_to_rad(self.goal_ticks)
    }

    /// Encoder reading of a true joint angle, rad (quantised to ticks).
    pub fn encoder_rad(&self, angle: f64) -> f64 {
        self.joint.ticks_to_rad(self.joint.rad_to_ticks(angle))
    }

    /// Set the P gain register (MX-series PID servos; Kp = P / 8), as a running servo
    /// takes a write to address 28. Returns false, changing nothing, for a compliance
    /// servo (AX-12), which has no P gain.
    pub fn set_p_gain(&mut self, p_gain: u8) -> bool {
        match &mut self.joint.gains {
            ServoGains::Pid { p, .. } => {
                *p = p_gain;
                true
            }
            ServoGains::Compliance { .. } => false,
        }
    }

    /// Set the D gain register (MX-series PID servos; Kd = D x 4 / 1000), as a running
    /// servo takes a write to address 26. Returns false, changing nothing, for a compliance
    /// servo (AX-12), which has no D gain.
    pub fn set_d_gain(&mut self, d_gain: u8) -> bool {
        match &mut self.joint.gains {
            ServoGains::Pid { d, .. } => {
                *d = d_gain;
                true
            }
            ServoGains::Compliance { .. } => false,
        }
    }

    /// The D gain register in force (`None` for a compliance servo).
    pub fn d_gain(&self) -> Option<u8> {
        self.joint.gains.d()
    }

    /// The P gain register in force (`None` for a compliance servo).
    pub fn p_gain(&self) -> Option<u8> {
        self.joint.gains.p()
    }

    /// Stall torque with the scale applied, N m.
    pub fn stall_torque(&self) -> f64 {
        self.joint.motor.stall_torque_nm * self.torque_scale
    }

    /// The motor command for one physics step of `dt` seconds at true angle `angle`.
    pub fn command(&mut self, angle: f64, dt: f64) -> MotorCommand {
        let w0 = self.joint.motor.no_load_speed_rad_s * self.speed_scale;
        let stall = self.stall_torque();
        if !self.torque_on {
            self.integral = 0.0;
            self.prev_error = 0.0;
            self.d_held = 0.0;
            self.d_age = 0;
            self.d_primed = false;
            return MotorCommand {
                target_vel: 0.0,
                damping: TORQUE_OFF_DAMPING,
                max_torque: TORQUE_OFF_FRICTION_NM,
            };
        }
        // Error in ticks, in the servo's own sense; the duty is turned back into the
        // joint's sense by the direction below.
        let enc = self.joint.rad_to_ticks(angle);
        let e = f64::from(self.goal_ticks) - f64::from(enc);
        let duty_servo = match self.joint.gains {
            ServoGains::Pid { p, i, d } => {
                let kp = f64::from(p) / 8.0;
                let ki = f64::from(i) * 1000.0 / 2048.0;
                let kd = f64::from(d) * 4.0 / 1000.0;
                self.integral = (self.integral + e * dt).clamp(-FULL_DUTY_COUNTS, FULL_DUTY_COUNTS);
                // The differentiated signal, sampled every `interval_steps` and held.
                let signal = if self.d_reading.on_position { -f64::from(enc) } else { e };
                if self.d_reading.on_position && !self.d_primed {
                    // The first sample after torque on: no derivative of a position from 0.
                    // (The error reading starts from an error of 0, as it always has.)
                    self.prev_error = signal;
                    self.d_primed = true;
                }
                self.d_age += 1;
                if self.d_age >= self.d_reading.interval_steps.max(1) {
                    self.d_held = (signal - self.prev_error) / (dt * f64::from(self.d_age));
                    self.prev_error = signal;
                    self.d_age = 0;
                }
                (kp * e + ki * self.integral + kd * self.d_held) / FULL_DUTY_COUNTS
            }
            ServoGains::Compliance { slope, margin } => {
                let mag = (e.abs() - f64::from(margin)).max(0.0) / f64::from(slope.max(1));
                mag * e.signum()
            }
        };
        let duty = self.joint.direction * (duty_servo * self.gain_scale).clamp(-1.0, 1.0) * self.torque_limit;
        MotorCommand {
            target_vel: duty * w0,
            damping: stall / w0,
            max_torque: stall * self.torque_limit,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn knee() -> JointConfig {
        let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
        cfg.joints[cfg.joint_index("LeftKneePitch").unwrap()].clone()
    }

    #[test]
    fn pid_duty_saturates_at_128_ticks_with_p_64() {
        // P = 64: Kp = 8 counts/tick, full duty (1023) at 128 ticks.
        let mut s = Servo::new(&knee());
        s.torque_on = true;
        s.set_goal_rad(0.0);
        let w0 = s.joint().motor.no_load_speed_rad_s;
        let tick = s.joint().servo.rad_per_tick();
        let c = s.command(-64.0 * tick, 1e-3);
        assert!(
            (c.target_vel.abs() - 0.5 * w0 * 512.0 / 511.5).abs() < 0.01 * w0,
            "{c:?}"
        );
        let c = s.command(-400.0 * tick, 1e-3);
        assert!((c.target_vel.abs() - w0).abs() < 1e-9);
        // Pushes toward the goal whatever the servo's direction.
        let c = s.command(0.3, 1e-3);
        assert!(c.target_vel < 0.0);
        let c = s.command(-0.3, 1e-3);
        assert!(c.target_vel > 0.0);
    }

    #[test]
    fn goal_is_clamped_to_the_limits_and_nan_ignored() {
        let mut s = Servo::new(&knee());
        s.set_goal_rad(10.0);
        assert!((s.goal_rad() - s.joint().max_rad).abs() <= s.joint().servo.rad_per_tick());
        s.set_goal_rad(f64::NAN);
        assert!((s.goal_rad() - s.joint().max_rad).abs() <= s.joint().servo.rad_per_tick());
    }

    #[test]
    fn a_p_gain_write_takes_effect_at_once() {
        let mut s = Servo::new(&knee());
        s.torque_on = true;
        s.set_goal_rad(0.0);
        let tick = s.joint().servo.rad_per_tick();
        let soft = s.command(-16.0 * tick, 1e-3).target_vel;
        assert!(s.set_p_gain(128));
        assert_eq!(s.p_gain(), Some(128));
        let stiff = s.command(-16.0 * tick, 1e-3).target_vel;
        // The knee ships at P = 64 (I = D = 0 or small): twice the P, twice the duty.
        assert!((stiff / soft - 2.0).abs() < 0.05, "{soft} -> {stiff}");
    }

    #[test]
    fn the_d_term_reads_the_error_or_the_position_over_its_interval() {
        let mut knee = knee();
        // P 1, D 1: nothing saturates (Kp 0.125, Kd 0.004 counts per tick, per tick/s).
        knee.gains = ServoGains::Pid { p: 1, i: 0, d: 1 };
        let tick = knee.servo.rad_per_tick();
        // Duty counts (the joint's sense) of each step's command for encoder positions `at` (ticks), the goal
        // stepping from 0 to `goal` ticks at step 3.
        let run = |reading: DTermReading, at: [f64; 6], goal: f64| -> Vec<f64> {
            let mut s = Servo::new(&knee);
            s.d_reading = reading;
            s.torque_on = true;
            s.set_goal_rad(0.0);
            let w0 = knee.motor.no_load_speed_rad_s;
            (0..6)
                .map(|k| {
                    if k == 3 {
                        s.set_goal_rad(goal * tick);
                    }
                    s.command(at[k] * tick, 1e-3).target_vel / w0 * 1023.0
                })
                .collect()
        };
        let still = [0.0; 6];
        let error = run(DTermReading::default(), still, 40.0);
        let pos = DTermReading {
            on_position: true,
            interval_steps: 1,
        };
        let position = run(pos, still, 40.0);
        // A 40-tick goal step kicks the error's derivative (40 000 ticks/s: 160 counts),
        // not the position's (only P's 5 counts).
        assert!(error[3] - error[2] > 150.0, "{error:?}");
        assert!((position[3] - position[2] - 5.0).abs() < 0.01, "{position:?}");
        // A 5-tick move at step 3: each step's derivative (20 counts) over 1 ms; sampled
        // every 3 ms and held, the move is first seen at step 5, a third as steep.
        let moved = [0.0, 0.0, 0.0, 5.0, 5.0, 5.0];
        let fast = run(pos, moved, 0.0);
        let slow = run(
            DTermReading {
                on_position: true,
                interval_steps: 3,
            },
            moved,
            0.0,
        );
        assert!((fast[3] - fast[4] + 20.0).abs() < 0.01, "{fast:?}");
        assert_eq!(slow[3], slow[4], "{slow:?}");
        assert!((slow[4] - slow[5] - 20.0 / 3.0).abs() < 0.01, "{slow:?}");
    }

    #[test]
    fn torque_off_is_passive() {
        let mut s = Servo::new(&knee());
        let c = s.command(1.0, 1e-3);
        assert_eq!(c.target_vel, 0.0);
        assert_eq!(c.max_torque, TORQUE_OFF_FRICTION_NM);
    }
}
