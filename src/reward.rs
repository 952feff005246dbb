//! The reward (METHOD.md section 5): safety, efficiency and smoothness terms. Pure.

use crate::config::Reward;

/// The reward of one frame and its terms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Terms {
    /// g_safe.
    pub safety: f64,
    /// g_eff.
    pub efficiency: f64,
    /// g_smooth.
    pub smoothness: f64,
    /// R = g_safe + g_eff + g_smooth.
    pub total: f64,
}

/// What the reward of a frame depends on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inputs {
    /// v_t in m/s.
    pub speed: f64,
    /// a_t in m/s^2.
    pub acceleration: f64,
    /// dt_t in s.
    pub dt: f64,
    /// c_t.
    pub unsafe_: bool,
    /// d_t in m, `None` with no pedestrian in view.
    pub distance: Option<f64>,
    /// Distance used on an unsafe frame with no pedestrian in view (`None`: the paper's
    /// behaviour, no safety term there).
    pub unseen_hazard_distance: Option<f64>,
}

/// g_safe = -(zeta v^2 / (d + eps) + eta 1(d = 0)) c_t; g_eff = mu v (1 - c_t);
/// g_smooth = -xi (a dt)^2.
pub fn reward(x: &Inputs, w: &Reward) -> Terms {
    let c = f64::from(u8::from(x.unsafe_));
    let d = x.distance.or(if x.unsafe_ {
        x.unseen_hazard_distance
    } else {
        None
    });
    let safety = match d {
        Some(d) => {
            let collision = if d == 0.0 { w.eta } else { 0.0 };
            -(w.zeta * x.speed * x.speed / (d + w.eps) + collision) * c
        }
        None => 0.0,
    };
    let efficiency = w.mu * x.speed * (1.0 - c);
    let smoothness = -w.xi * (x.acceleration * x.dt).powi(2);
    Terms {
        safety,
        efficiency,
        smoothness,
        total: safety + efficiency + smoothness,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inputs(speed: f64, unsafe_: bool, distance: Option<f64>) -> Inputs {
        Inputs {
            speed,
            acceleration: 0.0,
            dt: 0.1,
            unsafe_,
            distance,
            unseen_hazard_distance: Some(15.0),
        }
    }

    #[test]
    fn safe_frame_earns_efficiency() {
        let t = reward(&inputs(10.0, false, Some(5.0)), &Reward::default());
        assert_eq!((t.safety, t.efficiency, t.smoothness), (0.0, 0.5, 0.0));
        assert_eq!(t.total, 0.5);
    }

    #[test]
    fn unsafe_frame_near_a_pedestrian() {
        let t = reward(&inputs(10.0, true, Some(5.0)), &Reward::default());
        assert!((t.safety - (-10.0 / 6.0)).abs() < 1e-12);
        assert_eq!(t.efficiency, 0.0);
        assert!((t.total + 1.6667).abs() < 1e-4);
    }

    #[test]
    fn collision_adds_eta() {
        let t = reward(&inputs(2.0, true, Some(0.0)), &Reward::default());
        assert!((t.safety - -(0.1 * 4.0 / 1.0 + 10.0)).abs() < 1e-12);
    }

    #[test]
    fn unseen_hazard_distance_and_the_papers_behaviour() {
        let t = reward(&inputs(10.0, true, None), &Reward::default());
        assert!((t.safety - -(10.0 / 16.0)).abs() < 1e-12);
        let mut x = inputs(10.0, true, None);
        x.unseen_hazard_distance = None;
        assert_eq!(reward(&x, &Reward::default()).total, 0.0);
        // A safe frame never uses the unseen distance.
        assert_eq!(
            reward(&inputs(10.0, false, None), &Reward::default()).safety,
            0.0
        );
    }

    #[test]
    fn smoothness_penalises_acceleration_over_dt() {
        let mut x = inputs(0.0, false, None);
        x.acceleration = -8.0;
        x.dt = 0.1;
        let t = reward(&x, &Reward::default());
        assert!((t.smoothness - -(0.5 * 0.64)).abs() < 1e-12);
    }
}
