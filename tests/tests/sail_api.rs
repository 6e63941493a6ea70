//! The real embed-server serving the tiny SAIL checkpoint of the golden
//! fixtures (`tests/fixtures/sail.tar.xz`, made by
//! `tests/parity/make_sail.py` with SAIL's own code; raw patches through
//! `vis_embed`, Mistral with 3-D M-RoPE, a bidirectional image block, a
//! sliding window shorter than it): `/v1/embed` with an image and a prompt
//! gives the mean of SAIL's hidden states at layer -2 over the prompt
//! positions and over a greedy answer's positions; images of different
//! sizes in one batch equal the items one by one; and `/v1/embeddings` with
//! chat messages equals `/v1/embed`.

use promptlam_tests::{Served, check_vlm_routes, sail_fixtures};

#[test]
fn sail_serves_its_reference_hidden_states_on_both_routes() {
    check_vlm_routes(
        &sail_fixtures(),
        &[Served {
            folder: "gqa-window",
            model: "gqa-window",
            model_type: "mistral",
        }],
        ["frame", "wide", "tall"],
    );
}
