//! window-open-v3 expert: come down beside the handle, then push it along +x.
//! Also holds the window expert window-close reuses.

use super::{Expert, action, hand_pos, move_towards, obj_pos};
use crate::EnvError;
use crate::sawyer::{ACTION_DIM, OBS_DIM};

/// Horizontal distance within which the hand stops hovering and descends.
const ALIGNED: f64 = 0.04;
/// Height difference within which the hand starts pushing.
const AT_HEIGHT: f64 = 0.02;

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Ok(Box::new(WindowExpert {
        contact_offset_x: -0.03,
        hover_height: 0.3,
        push_x: 0.1,
    }))
}

/// Hover over a point beside the handle, descend to it, then push in x.
pub(super) struct WindowExpert {
    /// x of the contact point relative to the handle (the side pushed from).
    pub contact_offset_x: f64,
    /// Height above the contact point while aligning.
    pub hover_height: f64,
    /// How far ahead in x the hand aims while pushing.
    pub push_x: f64,
}

impl Expert for WindowExpert {
    fn act(&mut self, obs: &[f64; OBS_DIM]) -> [f64; ACTION_DIM] {
        let hand = hand_pos(obs);
        let handle = obj_pos(obs);
        let contact = [
            handle[0] + self.contact_offset_x,
            handle[1] - 0.03,
            handle[2] - 0.08,
        ];
        let horizontal = ((hand[0] - contact[0]).powi(2) + (hand[1] - contact[1]).powi(2)).sqrt();
        let target = if horizontal > ALIGNED {
            [contact[0], contact[1], contact[2] + self.hover_height]
        } else if (hand[2] - contact[2]).abs() > AT_HEIGHT {
            contact
        } else {
            [contact[0] + self.push_x, contact[1], contact[2]]
        };
        action(move_towards(hand, target, 25.0), 1.0)
    }
}
