//! Dense integration (paper §3.3): the output is a weighted sum of the base prediction and
//! every step's prediction, `Σ_k w_k·d_k`.

use crate::error::{check_len, Error};

/// `acc ← w·d` when `first`, else `acc ← acc + w·d`.
pub fn accumulate(acc: &mut [f32], d: &[f32], w: f32, first: bool) -> Result<(), Error> {
    check_len("disparity", d.len(), acc.len())?;
    if first {
        for (a, &v) in acc.iter_mut().zip(d) {
            *a = w * v;
        }
    } else if w != 0.0 {
        for (a, &v) in acc.iter_mut().zip(d) {
            *a += w * v;
        }
    }
    Ok(())
}
