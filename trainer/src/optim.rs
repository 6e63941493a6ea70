//! Adam/AdamW with state we can checkpoint, and the learning-rate schedule.
//!
//! tch's built-in optimisers do not expose their moment estimates, so a
//! resumed run would restart Adam from zero. This one keeps them as plain
//! tensors saved beside the weights, so a resumed run continues exactly.
//! With `weight_decay = 0` (the paper's value) AdamW is Adam.

use std::path::Path;

use tch::{Kind, Tensor, nn};

use crate::TrainerError;

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

/// Decoupled-weight-decay Adam over one VarStore's trainable variables.
pub struct AdamW {
    params: Vec<(String, Tensor)>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    weight_decay: f64,
    step: i64,
}

impl AdamW {
    pub fn new(vs: &nn::VarStore, weight_decay: f64) -> Self {
        let mut params: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = |p: &[(String, Tensor)]| p.iter().map(|(_, t)| t.zeros_like()).collect();
        Self {
            exp_avg: zeros(&params),
            exp_avg_sq: zeros(&params),
            params,
            weight_decay,
            step: 0,
        }
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// Global L2 norm of the gradients, clipped to `max_norm` if given.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        let grads: Vec<Tensor> = self
            .params
            .iter()
            .map(|(_, p)| p.grad())
            .filter(Tensor::defined)
            .collect();
        let total = grads
            .iter()
            .map(|g| g.pow_tensor_scalar(2).sum(Kind::Float).double_value(&[]))
            .sum::<f64>()
            .sqrt();
        if total > max_norm {
            let scale = max_norm / (total + 1e-6);
            for mut g in grads {
                let _ = g.g_mul_scalar_(scale);
            }
        }
        total
    }

    /// One update with learning rate `lr`, in place as PyTorch's AdamW does
    /// it: the moments are updated without temporaries (`lerp_`,
    /// `addcmul_`) and the parameter by one `addcdiv_`, so a step makes two
    /// parameter-sized temporaries instead of eight (a step of the paper's
    /// 63M-parameter LAM streams far less memory).
    pub fn step(&mut self, lr: f64) {
        self.step += 1;
        if lr == 0.0 {
            // Neither the decay nor the update would change a parameter.
            return;
        }
        let bias1 = 1.0 - BETA1.powi(self.step as i32);
        let bias2 = 1.0 - BETA2.powi(self.step as i32);
        tch::no_grad(|| {
            for (i, (_, p)) in self.params.iter_mut().enumerate() {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                if self.weight_decay != 0.0 {
                    let _ = p.g_mul_scalar_(1.0 - lr * self.weight_decay);
                }
                let m = &mut self.exp_avg[i];
                // m ← β1·m + (1 − β1)·g
                let _ = m.lerp_(&g, 1.0 - BETA1);
                // v ← β2·v + (1 − β2)·g²
                let v = &mut self.exp_avg_sq[i];
                let _ = v.g_mul_scalar_(BETA2).addcmul_(&g, &(&g * (1.0 - BETA2)));
                // p ← p − lr/bias1 · m / (√(v/bias2) + ε); addcdiv_ has no
                // scale, so it goes into the denominator.
                let mut denom = (&*v / bias2).sqrt_();
                let _ = denom.g_add_scalar_(EPS).g_mul_scalar_(-bias1 / lr);
                let _ = p.addcdiv_(m, &denom);
            }
        });
    }

    pub fn steps_taken(&self) -> i64 {
        self.step
    }

    /// Saves the moments and step count.
    pub fn save(&self, path: &Path) -> Result<(), TrainerError> {
        let mut named: Vec<(String, Tensor)> = Vec::with_capacity(2 * self.params.len() + 1);
        for (i, (name, _)) in self.params.iter().enumerate() {
            named.push((format!("m.{name}"), self.exp_avg[i].shallow_clone()));
            named.push((format!("v.{name}"), self.exp_avg_sq[i].shallow_clone()));
        }
        named.push(("step".into(), Tensor::from_slice(&[self.step])));
        Tensor::save_multi(&named, path)?;
        Ok(())
    }

    /// Restores what [`AdamW::save`] wrote (same network layout).
    pub fn load(&mut self, path: &Path) -> Result<(), TrainerError> {
        let loaded: std::collections::HashMap<String, Tensor> =
            Tensor::load_multi(path)?.into_iter().collect();
        let missing = |k: &str| {
            TrainerError::Config(format!(
                "optimiser state {} lacks `{k}`: was it saved by another network?",
                path.display()
            ))
        };
        for (i, (name, p)) in self.params.iter().enumerate() {
            let m = loaded
                .get(&format!("m.{name}"))
                .ok_or_else(|| missing(name))?;
            let v = loaded
                .get(&format!("v.{name}"))
                .ok_or_else(|| missing(name))?;
            self.exp_avg[i] = m.to_device(p.device());
            self.exp_avg_sq[i] = v.to_device(p.device());
        }
        self.step = loaded
            .get("step")
            .ok_or_else(|| missing("step"))?
            .int64_value(&[0]);
        Ok(())
    }
}

/// Linear warm-up from 0 over `warmup` steps, then linear decay to 0 at `total`.
pub fn learning_rate(base: f64, step: usize, warmup: usize, total: usize) -> f64 {
    if step < warmup {
        base * (step + 1) as f64 / warmup as f64
    } else if total <= warmup {
        base
    } else {
        base * (total.saturating_sub(step)) as f64 / (total - warmup) as f64
    }
}

#[cfg(test)]
mod tests {
    use tch::Device;
    use tch::nn::Module;

    use super::*;

    #[test]
    fn schedule_warms_up_then_decays_to_zero() {
        assert_eq!(learning_rate(1.0, 0, 4, 10), 0.25);
        assert_eq!(learning_rate(1.0, 3, 4, 10), 1.0);
        assert_eq!(learning_rate(1.0, 4, 4, 10), 1.0);
        assert!((learning_rate(1.0, 7, 4, 10) - 0.5).abs() < 1e-12);
        assert_eq!(learning_rate(1.0, 10, 4, 10), 0.0);
        assert_eq!(learning_rate(1.0, 0, 0, 10), 1.0);
    }

    /// Matches tch's own Adam on a small regression, and fits it.
    #[test]
    fn adam_matches_torch_adam_and_learns() {
        let run = |ours: bool| {
            tch::manual_seed(0);
            let vs = nn::VarStore::new(Device::Cpu);
            let lin = nn::linear(vs.root() / "l", 3, 1, Default::default());
            let x = Tensor::randn([64, 3], (Kind::Float, Device::Cpu));
            let y = x.matmul(&Tensor::from_slice(&[1.0f32, -2.0, 0.5]).view([3, 1])) + 0.3;
            let mut mine = AdamW::new(&vs, 0.0);
            let mut theirs = nn::OptimizerConfig::build(nn::Adam::default(), &vs, 1e-2).unwrap();
            let mut last = 0.0;
            for _ in 0..300 {
                let loss = lin.forward(&x).mse_loss(&y, tch::Reduction::Mean);
                if ours {
                    mine.zero_grad();
                    loss.backward();
                    mine.step(1e-2);
                } else {
                    theirs.backward_step(&loss);
                }
                last = loss.double_value(&[]);
            }
            (last, lin.ws.shallow_clone())
        };
        let (ours_loss, ours_w) = run(true);
        let (theirs_loss, theirs_w) = run(false);
        assert!(ours_loss < 1e-2, "loss {ours_loss}");
        let diff = (ours_w - theirs_w).abs().max().double_value(&[]);
        assert!(
            diff < 1e-4,
            "weights differ from torch's Adam by {diff} (losses {ours_loss} vs {theirs_loss})"
        );
    }

    #[test]
    fn state_round_trips() {
        let vs = nn::VarStore::new(Device::Cpu);
        let lin = nn::linear(vs.root() / "l", 2, 2, Default::default());
        let mut opt = AdamW::new(&vs, 0.1);
        let loss = lin
            .forward(&Tensor::ones([1, 2], (Kind::Float, Device::Cpu)))
            .sum(Kind::Float);
        loss.backward();
        opt.step(1e-3);
        let path = std::env::temp_dir().join(format!("adamw-{}.ot", std::process::id()));
        opt.save(&path).unwrap();
        let mut back = AdamW::new(&vs, 0.1);
        back.load(&path).unwrap();
        assert_eq!(back.steps_taken(), 1);
        for (a, b) in opt.exp_avg_sq.iter().zip(&back.exp_avg_sq) {
            assert!(a.equal(b));
        }
        std::fs::remove_file(&path).unwrap();
    }
}
