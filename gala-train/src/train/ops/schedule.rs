//! Learning-rate schedules of Scaffold-GS / 3DGS.

/// 3DGS's `get_expon_lr_func` (used by Scaffold-GS for every group it schedules): the
/// learning rate at `step`, log-linear from `lr_init` (step 0) to `lr_final`
/// (`step ≥ max_steps`), times a delay factor
/// `lr_delay_mult + (1 − lr_delay_mult)·sin(π/2·clip(step / lr_delay_steps, 0, 1))` when
/// `lr_delay_steps > 0`. Returns 0 when `lr_init == lr_final == 0`; `max_steps = 0` gives
/// `lr_final`. Learning rates must be positive otherwise (as in the original, a zero or
/// negative rate yields NaN through the logarithm).
pub fn expon_lr(
    step: u64,
    lr_init: f64,
    lr_final: f64,
    lr_delay_mult: f64,
    lr_delay_steps: u64,
    max_steps: u64,
) -> f64 {
    if lr_init == 0.0 && lr_final == 0.0 {
        return 0.0;
    }
    let delay = if lr_delay_steps > 0 {
        let s = (step as f64 / lr_delay_steps as f64).clamp(0.0, 1.0);
        lr_delay_mult + (1.0 - lr_delay_mult) * (0.5 * std::f64::consts::PI * s).sin()
    } else {
        1.0
    };
    let t = if max_steps == 0 {
        1.0
    } else {
        (step as f64 / max_steps as f64).clamp(0.0, 1.0)
    };
    delay * (lr_init.ln() * (1.0 - t) + lr_final.ln() * t).exp()
}
