//! peg-insert-side-v3 expert: come down on the peg, grip it, line it up
//! with the hole from outside the box, then push it in along x. MetaWorld's
//! policy, except that it only descends onto a peg lying on the table
//! ([`LIFTED_Z`]).

use super::{Expert, action, goal_pos, hand_pos, move_towards, obj_pos};
use crate::EnvError;
use crate::sawyer::{ACTION_DIM, OBS_DIM, Vec3};

/// The hole line: x past the deepest hole (overshooting is harmless) and
/// the height the peg is carried at; y comes from the goal.
const HOLE_X: f64 = -0.35;
const HOLE_Z: f64 = 0.16;
/// How far out along x the peg is lined up before it goes in.
const APPROACH_OFFSET_X: f64 = 0.4;
/// Above this height the peg is off the table, i.e. held. Not in MetaWorld's
/// policy, which goes back down to the peg whenever the peg sags more than
/// 2.5 cm below the hand, even in the air; carried towards a far hole, the
/// peg often sags that much, and chasing it drags it back to the table
/// (MetaWorld's own expert solves only 40 of its 50 MT1 peg tasks that way).
const LIFTED_Z: f64 = 0.04;

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Ok(Box::new(PegInsertSideExpert))
}

pub struct PegInsertSideExpert;

fn xy_dist(a: Vec3, b: Vec3) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

impl PegInsertSideExpert {
    fn desired_pos(hand: Vec3, peg: Vec3, goal: Vec3) -> Vec3 {
        let hole = [HOLE_X, goal[1], HOLE_Z];
        let yz_to_hole = ((peg[1] - hole[1]).powi(2) + (peg[2] - hole[2]).powi(2)).sqrt();
        if xy_dist(hand, peg) > 0.04 {
            [peg[0], peg[1], peg[2] + 0.3]
        } else if (hand[2] - peg[2]).abs() > 0.025 && peg[2] < LIFTED_Z {
            peg
        } else if yz_to_hole > 0.03 {
            [hole[0] + APPROACH_OFFSET_X, hole[1], hole[2]]
        } else {
            hole
        }
    }

    fn grab_effort(hand: Vec3, peg: Vec3) -> f64 {
        if xy_dist(hand, peg) > 0.04 || (hand[2] - peg[2]).abs() > 0.15 {
            -1.0
        } else {
            0.6
        }
    }
}

impl Expert for PegInsertSideExpert {
    fn act(&mut self, obs: &[f64; OBS_DIM]) -> [f64; ACTION_DIM] {
        let (hand, peg) = (hand_pos(obs), obj_pos(obs));
        let target = Self::desired_pos(hand, peg, goal_pos(obs));
        action(
            move_towards(hand, target, 25.0),
            Self::grab_effort(hand, peg),
        )
    }
}
