//! Fused linear layers and MLP chains on the CPU, term by term like the kernels
//! (`shaders/linear_*.wgsl`).

use super::super::mlp::{Activation, Mlp};
use crate::raster::reference::Real;

/// `act(z)` in the kernels' numerically stable forms (no infinite intermediates).
pub fn activate<R: Real>(z: R, act: Activation) -> R {
    match act {
        Activation::Identity => z,
        Activation::Relu => z.max(R::zero()),
        Activation::Tanh => {
            let t = (R::c(-2.0) * z.abs()).exp();
            let r = (R::one() - t) / (R::one() + t);
            if z < R::zero() {
                -r
            } else {
                r
            }
        }
        Activation::Sigmoid => {
            let e = (-z.abs()).exp();
            let s = R::one() / (R::one() + e);
            if z < R::zero() {
                e * s
            } else {
                s
            }
        }
    }
}

/// `act'(z)` from the saved output `y = act(z)`: Relu `y > 0`, Tanh `1 − y²`, Sigmoid
/// `y(1 − y)`.
pub fn activate_grad<R: Real>(y: R, act: Activation) -> R {
    match act {
        Activation::Identity => R::one(),
        Activation::Relu => {
            if y > R::zero() {
                R::one()
            } else {
                R::zero()
            }
        }
        Activation::Tanh => R::one() - y * y,
        Activation::Sigmoid => y * (R::one() - y),
    }
}

/// `y[b][o] = act(bias[o] + Σ_i x[b][i]·w[o][i])` for `b < batch`: `x [batch][inputs]`,
/// `w [outputs][inputs]`, `bias [outputs]`, `y [batch][outputs]` (row-major; slices may be
/// longer, only the first `batch` rows are touched).
///
/// # Panics
/// When a slice is shorter than its shape (the twin is for tests).
#[allow(clippy::too_many_arguments)]
pub fn linear_forward<R: Real>(
    x: &[R],
    w: &[R],
    bias: &[R],
    batch: usize,
    inputs: usize,
    outputs: usize,
    act: Activation,
    y: &mut [R],
) {
    for b in 0..batch {
        let xr = &x[b * inputs..(b + 1) * inputs];
        for o in 0..outputs {
            let wr = &w[o * inputs..(o + 1) * inputs];
            let mut z = bias[o];
            for i in 0..inputs {
                z += xr[i] * wr[i];
            }
            y[b * outputs + o] = activate(z, act);
        }
    }
}

/// Backward of [`linear_forward`] from the saved output `y` and `dy [batch][outputs]`:
/// `dz = dy ⊙ act'(y)`; `dx [batch][inputs] = dz·W` (when given), `dw [outputs][inputs] =
/// Σ_b dz[b]ᵀ x[b]`, `db [outputs] = Σ_b dz[b]`. Everything is overwritten.
///
/// # Panics
/// When a slice is shorter than its shape (the twin is for tests).
#[allow(clippy::too_many_arguments)]
pub fn linear_backward<R: Real>(
    x: &[R],
    w: &[R],
    y: &[R],
    dy: &[R],
    batch: usize,
    inputs: usize,
    outputs: usize,
    act: Activation,
    dx: Option<&mut [R]>,
    dw: &mut [R],
    db: &mut [R],
) {
    let dz: Vec<R> = (0..batch * outputs)
        .map(|k| dy[k] * activate_grad(y[k], act))
        .collect();
    dw[..outputs * inputs].fill(R::zero());
    db[..outputs].fill(R::zero());
    for b in 0..batch {
        for o in 0..outputs {
            let d = dz[b * outputs + o];
            db[o] += d;
            for i in 0..inputs {
                dw[o * inputs + i] += d * x[b * inputs + i];
            }
        }
    }
    if let Some(dx) = dx {
        for b in 0..batch {
            for i in 0..inputs {
                let mut acc = R::zero();
                for o in 0..outputs {
                    acc += dz[b * outputs + o] * w[o * inputs + i];
                }
                dx[b * inputs + i] = acc;
            }
        }
    }
}

/// Forward of `mlp` over `batch` rows of `x [batch][mlp.inputs()]` with the weights at
/// `mlp`'s offsets in the flat `params`: the output of every layer, `[layer][batch][out]`
/// (the last is the MLP's output).
///
/// # Panics
/// When `params` or `x` is too short (the twin is for tests).
pub fn mlp_forward<R: Real>(mlp: &Mlp, params: &[R], x: &[R], batch: usize) -> Vec<Vec<R>> {
    let mut outs: Vec<Vec<R>> = Vec::new();
    for l in mlp.layers() {
        let (i, o) = (l.inputs as usize, l.outputs as usize);
        let input = outs.last().map_or(x, |v| v.as_slice());
        let mut y = vec![R::zero(); batch * o];
        let w = &params[l.w_off as usize..l.w_off as usize + o * i];
        let b = &params[l.b_off as usize..l.b_off as usize + o];
        linear_forward(input, w, b, batch, i, o, l.act, &mut y);
        outs.push(y);
    }
    outs
}

/// Backward of [`mlp_forward`] (`acts` = its result) for `dy [batch][mlp.outputs()]`:
/// writes (overwrites) every layer's weight and bias gradients at `mlp`'s offsets in the
/// flat `grads`, and returns `dx [batch][mlp.inputs()]`.
///
/// # Panics
/// When a slice is too short (the twin is for tests).
pub fn mlp_backward<R: Real>(
    mlp: &Mlp,
    params: &[R],
    x: &[R],
    acts: &[Vec<R>],
    dy: &[R],
    batch: usize,
    grads: &mut [R],
) -> Vec<R> {
    let mut d = dy[..batch * mlp.outputs() as usize].to_vec();
    for (k, l) in mlp.layers().iter().enumerate().rev() {
        let (i, o) = (l.inputs as usize, l.outputs as usize);
        let input = if k == 0 { x } else { acts[k - 1].as_slice() };
        let w = &params[l.w_off as usize..l.w_off as usize + o * i];
        let mut dx = vec![R::zero(); batch * i];
        let mut dw = vec![R::zero(); o * i];
        let mut db = vec![R::zero(); o];
        linear_backward(
            input,
            w,
            &acts[k],
            &d,
            batch,
            i,
            o,
            l.act,
            Some(&mut dx),
            &mut dw,
            &mut db,
        );
        grads[l.w_off as usize..l.w_off as usize + o * i].copy_from_slice(&dw);
        grads[l.b_off as usize..l.b_off as usize + o].copy_from_slice(&db);
        d = dx;
    }
    d
}
