//! The real embed-server serving the tiny Moondream-2 checkpoint of the
//! committed fixtures (`tests/fixtures/moondream.tar.xz`, made by
//! `tests/parity/make_moondream.py` with Moondream's own code): `/v1/embed`
//! with an image and a prompt gives the mean of the code's hidden states at
//! layer -2 over the prompt positions (BOS, the image's 729 features, the
//! query's ids) and over a greedy answer's positions; images of one, 2x4
//! and 4x2 crops in one batch equal the items one by one; and
//! `/v1/embeddings` with chat messages equals `/v1/embed`.

use promptlam_tests::{Served, check_vlm_routes, moondream_fixtures};

#[test]
fn moondream_serves_the_codes_hidden_states_on_both_routes() {
    check_vlm_routes(
        &moondream_fixtures(),
        &[Served {
            folder: "moondream",
            model: "moondream",
            model_type: "moondream1",
        }],
        ["frame", "wide", "tall"],
    );
}
