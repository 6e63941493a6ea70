//! UniVLA's latent action model (Bu et al. 2025, "Learning to Act Anywhere
//! with Task-centric Latent Actions") on the LAPO-Trans blocks, as the
//! paper re-implements it for its baseline.
//!
//! UniVLA's IDM and FDM are transformers over DINOv2 features of the
//! frames, the FDM predicting the next frame's features; its learned
//! action queries read the latent action out of the IDM, and the task
//! instruction's (T5) tokens join the sequence of both nets in its first
//! stage. Here every frame is one stored feature vector (the server pools
//! a frame's tokens into one), so a frame is one token, and the
//! instruction is one token too:
//!
//! * [`TokenIdm`]: `[query, f_{t-k+1} … f_t, f_{t+1}, (instruction)]` with
//!   learned positions for the frames; the query's final state is `z`.
//! * [`TokenFdm`]: `[z tokens…, f_t, (instruction)]`; the frame token's
//!   final state, mapped back to the feature width, predicts `f_{t+1}`.
//!   It takes one latent per stage it serves: UniVLA's second stage
//!   decodes from the new task-centric latent and the frozen first stage's
//!   task-irrelevant one.
//!
//! Latents are continuous, bounded by `latent_action_dim` (the paper's
//! LAMs drop LAPO's quantisation, and so does this baseline). Widths,
//! depths and heads are the LAPO-Trans keys (`idm_*`, `fdm_*`,
//! `pre_norm`, `normalize_qk`); `patch_size` has no use here.

use tch::Tensor;
use tch::nn;

use super::trans::{Body, BodySpec, EMBED_INIT};
use super::{NetError, check_input, check_min, config_error, init};
use crate::config::{Config, Lam};

/// What the nets read: the features' width, the instruction's, if any.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TokenInputs {
    pub feature_dim: i64,
    /// `None`: the net takes no instruction (UniVLA's second stage).
    pub instruction_dim: Option<i64>,
}

fn check_inputs(net: &'static str, cfg: &Lam, inputs: TokenInputs) -> Result<(), NetError> {
    check_min(net, "latent_action_dim", cfg.latent_action_dim, 1)?;
    check_min(net, "feature_dim", inputs.feature_dim, 1)?;
    if let Some(d) = inputs.instruction_dim {
        check_min(net, "instruction_dim", d, 1)?;
    }
    if cfg.fdm_use_cross_attn {
        return Err(config_error(
            net,
            "fdm_use_cross_attn is not supported: the latent actions are tokens of the sequence"
                .into(),
        ));
    }
    Ok(())
}

/// The instruction's token, `[B, 1, d]`, when the net takes one.
fn instruction_token(
    net: &'static str,
    proj: Option<&nn::Linear>,
    instruction: Option<&Tensor>,
    batch: i64,
    dim: Option<i64>,
) -> Result<Option<Tensor>, NetError> {
    match (proj, instruction) {
        (Some(proj), Some(x)) => {
            check_input(net, "instruction", x, &[Some(batch), dim], &proj.ws)?;
            Ok(Some(x.apply(proj).unsqueeze(1)))
        }
        (None, None) => Ok(None),
        (Some(_), None) => Err(config_error(
            net,
            "this net was built to take the task instruction's embedding, and none was given"
                .into(),
        )),
        (None, Some(_)) => Err(config_error(
            net,
            "this net was built without the task instruction, and one was given".into(),
        )),
    }
}

/// `(features of the frame stack and the next frame, instruction) → z`.
#[derive(Debug)]
pub struct TokenIdm {
    input: nn::Linear,
    pos_embedding: Tensor,
    query: Tensor,
    instruction: Option<nn::Linear>,
    body: Body,
    head: nn::Linear,
    frames: i64,
    inputs: TokenInputs,
}

impl TokenIdm {
    /// Reads `general.frame_stack` and the LAPO-Trans keys in `lam`.
    pub fn new(p: &nn::Path, c: &Config, inputs: TokenInputs) -> Result<Self, NetError> {
        const NET: &str = "UniVLA IDM";
        let (cfg, frame_stack) = (&c.lam, c.general.frame_stack as i64);
        check_inputs(NET, cfg, inputs)?;
        check_min(NET, "frame_stack", frame_stack, 1)?;
        let spec = BodySpec::idm(NET, cfg)?;
        let (d, frames) = (spec.dim, frame_stack + 1);
        Ok(TokenIdm {
            input: init::linear(p / "input", inputs.feature_dim, d),
            pos_embedding: p.var("pos_embedding", &[1, frames, d], EMBED_INIT),
            query: p.var("query", &[1, 1, d], EMBED_INIT),
            instruction: inputs
                .instruction_dim
                .map(|l| init::linear(p / "instruction", l, d)),
            body: Body::new(&(p / "body"), &spec),
            head: init::linear(p / "head", d, cfg.latent_action_dim),
            frames,
            inputs,
        })
    }

    /// `features`: `[B, frame_stack + 1, feature_dim]` (oldest first, the
    /// next frame last), `instruction`: `[B, instruction_dim]` for a net
    /// built with one → `z`: `[B, latent_action_dim]`.
    pub fn forward(
        &self,
        features: &Tensor,
        instruction: Option<&Tensor>,
    ) -> Result<Tensor, NetError> {
        const NET: &str = "UniVLA IDM";
        let dims = [None, Some(self.frames), Some(self.inputs.feature_dim)];
        let batch = check_input(NET, "features", features, &dims, &self.head.ws)?;
        let frames = features.apply(&self.input) + &self.pos_embedding;
        let mut tokens = vec![self.query.expand([batch, -1, -1], false), frames];
        tokens.extend(instruction_token(
            NET,
            self.instruction.as_ref(),
            instruction,
            batch,
            self.inputs.instruction_dim,
        )?);
        let x = self.body.forward(&Tensor::cat(&tokens, 1), None);
        Ok(x.select(1, 0).apply(&self.head))
    }
}

/// `(features of o_t, latent actions, instruction) → features of o_{t+1}`.
#[derive(Debug)]
pub struct TokenFdm {
    input: nn::Linear,
    /// One projection per latent action it takes.
    actions: Vec<nn::Linear>,
    instruction: Option<nn::Linear>,
    body: Body,
    head: nn::Linear,
    inputs: TokenInputs,
    latent_action_dim: i64,
}

impl TokenFdm {
    /// `latents`: how many latent actions it decodes from (at least 1).
    pub fn new(
        p: &nn::Path,
        c: &Config,
        inputs: TokenInputs,
        latents: usize,
    ) -> Result<Self, NetError> {
        const NET: &str = "UniVLA FDM";
        let cfg = &c.lam;
        check_inputs(NET, cfg, inputs)?;
        check_min(NET, "latents", latents as i64, 1)?;
        // `check_inputs` refused cross-attention: one token sequence here.
        let spec = BodySpec::fdm(NET, cfg)?;
        let d = spec.dim;
        Ok(TokenFdm {
            input: init::linear(p / "input", inputs.feature_dim, d),
            actions: (0..latents)
                .map(|i| init::linear(p / format!("action{i}"), cfg.latent_action_dim, d))
                .collect(),
            instruction: inputs
                .instruction_dim
                .map(|l| init::linear(p / "instruction", l, d)),
            body: Body::new(&(p / "body"), &spec),
            head: init::linear(p / "head", d, inputs.feature_dim),
            inputs,
            latent_action_dim: cfg.latent_action_dim,
        })
    }

    /// `current`: `[B, feature_dim]`, `latents`: as many `[B,
    /// latent_action_dim]` as the net was built for, `instruction` as for
    /// [`TokenIdm::forward`] → `[B, feature_dim]`.
    pub fn forward(
        &self,
        current: &Tensor,
        latents: &[&Tensor],
        instruction: Option<&Tensor>,
    ) -> Result<Tensor, NetError> {
        const NET: &str = "UniVLA FDM";
        let like = &self.head.ws;
        let batch = check_input(
            NET,
            "current",
            current,
            &[None, Some(self.inputs.feature_dim)],
            like,
        )?;
        if latents.len() != self.actions.len() {
            return Err(config_error(
                NET,
                format!(
                    "built for {} latent action(s), given {}",
                    self.actions.len(),
                    latents.len()
                ),
            ));
        }
        let mut tokens = Vec::with_capacity(latents.len() + 2);
        for (z, proj) in latents.iter().zip(&self.actions) {
            check_input(
                NET,
                "z",
                z,
                &[Some(batch), Some(self.latent_action_dim)],
                like,
            )?;
            tokens.push(z.apply(proj).unsqueeze(1));
        }
        tokens.push(current.apply(&self.input).unsqueeze(1));
        tokens.extend(instruction_token(
            NET,
            self.instruction.as_ref(),
            instruction,
            batch,
            self.inputs.instruction_dim,
        )?);
        let x = self.body.forward(&Tensor::cat(&tokens, 1), None);
        Ok(x.select(1, latents.len() as i64).apply(&self.head))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;
    use crate::nets::test_util::{assert_all_grads_nonzero, randn};
    use tch::Device;

    /// A tiny LAPO-Trans config with `edit` applied to its `lam` keys.
    fn tiny_with(edit: impl FnOnce(&mut Lam)) -> Config {
        let mut c = Config::preset(Preset::LapoTrans);
        c.general.frame_stack = 2;
        let lam = &mut c.lam;
        lam.latent_action_dim = 6;
        (lam.idm_hidden_dim, lam.idm_num_layers, lam.idm_num_heads) = (16, 2, 2);
        (lam.fdm_hidden_dim, lam.fdm_num_layers, lam.fdm_num_heads) = (8, 2, 2);
        edit(lam);
        c
    }

    fn tiny() -> Config {
        tiny_with(|_| ())
    }

    const WITH: TokenInputs = TokenInputs {
        feature_dim: 10,
        instruction_dim: Some(5),
    };
    const WITHOUT: TokenInputs = TokenInputs {
        feature_dim: 10,
        instruction_dim: None,
    };

    #[test]
    fn shapes_and_gradients_with_and_without_the_instruction() {
        tch::manual_seed(0);
        for (inputs, instruction) in [(WITH, Some(randn(&[3, 5]))), (WITHOUT, None)] {
            let vs = nn::VarStore::new(Device::Cpu);
            let idm = TokenIdm::new(&(vs.root() / "idm"), &tiny(), inputs).unwrap();
            let z = idm
                .forward(&randn(&[3, 3, 10]), instruction.as_ref())
                .unwrap();
            assert_eq!(z.size(), [3, 6]);
            assert_all_grads_nonzero(&vs, &z);

            let vs = nn::VarStore::new(Device::Cpu);
            let fdm = TokenFdm::new(&vs.root(), &tiny(), inputs, 2).unwrap();
            let (z1, z2) = (randn(&[3, 6]), randn(&[3, 6]));
            let y = fdm
                .forward(&randn(&[3, 10]), &[&z1, &z2], instruction.as_ref())
                .unwrap();
            assert_eq!(y.size(), [3, 10]);
            assert_all_grads_nonzero(&vs, &y);
        }
    }

    #[test]
    fn outputs_depend_on_every_input() {
        tch::manual_seed(1);
        let differs = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]) > 1e-6;
        let vs = nn::VarStore::new(Device::Cpu);
        let idm = TokenIdm::new(&vs.root(), &tiny(), WITH).unwrap();
        let (f, l) = (randn(&[2, 3, 10]), randn(&[2, 5]));
        let z = idm.forward(&f, Some(&l)).unwrap();
        let next_changed = Tensor::cat(&[f.narrow(1, 0, 2), randn(&[2, 1, 10])], 1);
        assert!(differs(&z, &idm.forward(&next_changed, Some(&l)).unwrap()));
        assert!(differs(
            &z,
            &idm.forward(&f, Some(&randn(&[2, 5]))).unwrap()
        ));

        let fdm = TokenFdm::new(&(vs.root() / "fdm"), &tiny(), WITH, 2).unwrap();
        let (c, z1, z2) = (randn(&[2, 10]), randn(&[2, 6]), randn(&[2, 6]));
        let y = fdm.forward(&c, &[&z1, &z2], Some(&l)).unwrap();
        let other = randn(&[2, 6]);
        assert!(differs(
            &y,
            &fdm.forward(&c, &[&other, &z2], Some(&l)).unwrap()
        ));
        assert!(differs(
            &y,
            &fdm.forward(&c, &[&z1, &other], Some(&l)).unwrap()
        ));
        assert!(differs(
            &y,
            &fdm.forward(&c, &[&z1, &z2], Some(&randn(&[2, 5]))).unwrap()
        ));
    }

    #[test]
    fn wrong_inputs_and_configs_are_errors() {
        let vs = nn::VarStore::new(Device::Cpu);
        let idm = TokenIdm::new(&vs.root(), &tiny(), WITH).unwrap();
        // Two frames where the stack of 2 and the next make 3; no instruction.
        assert!(
            idm.forward(&randn(&[2, 2, 10]), Some(&randn(&[2, 5])))
                .is_err()
        );
        let err = idm.forward(&randn(&[2, 3, 10]), None).unwrap_err();
        assert!(err.to_string().contains("instruction"), "{err}");
        let fdm = TokenFdm::new(&(vs.root() / "fdm"), &tiny(), WITHOUT, 1).unwrap();
        let z = randn(&[2, 6]);
        let err = fdm.forward(&randn(&[2, 10]), &[&z, &z], None).unwrap_err();
        assert!(err.to_string().contains("1 latent"), "{err}");
        assert!(
            fdm.forward(&randn(&[2, 10]), &[&z], Some(&randn(&[2, 5])))
                .is_err()
        );
        let cross = tiny_with(|l| l.fdm_use_cross_attn = true);
        let err = TokenFdm::new(&(vs.root() / "cross"), &cross, WITHOUT, 1).unwrap_err();
        assert!(err.to_string().contains("fdm_use_cross_attn"), "{err}");
        let heads = tiny_with(|l| l.idm_num_heads = 3);
        assert!(TokenIdm::new(&(vs.root() / "heads"), &heads, WITH).is_err());
    }
}
