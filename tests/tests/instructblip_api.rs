//! The real embed-server serving the tiny InstructBLIP checkpoints of
//! `tests/parity/make_instructblip.py` (EVA/BLIP tower, the Q-Former
//! conditioned on the prompt, Llama): `/v1/embed` with an image and a
//! prompt gives the mean of transformers' hidden states at layer -2 over
//! the prompt positions and over a greedy answer's positions, in the hub
//! layout (cross-attention every other layer) and with cross-attention in
//! every layer; images of different sizes in one batch equal the items one
//! by one; and `/v1/embeddings` with chat messages equals `/v1/embed`.

use promptlam_tests::{Served, check_vlm_routes, instructblip_models};

#[test]
fn instructblip_serves_transformers_hidden_states_on_both_routes() {
    check_vlm_routes(
        &instructblip_models(),
        &[
            Served {
                folder: "instructblip-hub",
                model: "instructblip",
                model_type: "instructblip",
            },
            Served {
                folder: "instructblip-f1",
                model: "instructblip-f1",
                model_type: "instructblip",
            },
        ],
        ["wide", "tall", "small"],
    );
}
