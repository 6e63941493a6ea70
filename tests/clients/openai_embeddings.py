"""Query embed-server's /v1/embeddings with the official OpenAI Python client.

Usage: openai_embeddings.py BASE_URL MODEL IMAGE_PNG PROMPT

Prints one JSON object: the vectors the client got for (1) an image data URI
as `input`, (2) a vLLM-style `messages` body (image_url + text) through
`extra_body`, (3) a text `input`, each with the client's default encoding
(base64, decoded by the client) and for (1) also with encoding_format=float.
"""

import base64
import json
import sys

from openai import OpenAI


def main() -> None:
    base_url, model, image_path, prompt = sys.argv[1:5]
    with open(image_path, "rb") as f:
        data_uri = "data:image/png;base64," + base64.b64encode(f.read()).decode()
    client = OpenAI(base_url=base_url + "/v1", api_key="test-key")
    image = client.embeddings.create(model=model, input=[data_uri])
    image_float = client.embeddings.create(model=model, input=[data_uri], encoding_format="float")
    chat = client.embeddings.create(
        model=model,
        input="",
        extra_body={
            "messages": [
                {
                    "role": "user",
                    "content": [{"type": "image_url", "image_url": {"url": data_uri}}],
                }
            ],
            "layer": -2,
            "reduce": "mean",
        },
    )
    text = client.embeddings.create(model=model, input=prompt)
    try:
        client.embeddings.create(model="not-this-model", input=[data_uri])
        wrong_model = None
    except Exception as e:  # the client raises NotFoundError on 404
        wrong_model = type(e).__name__
    print(
        json.dumps(
            {
                "image": image.data[0].embedding,
                "image_float": image_float.data[0].embedding,
                "chat": chat.data[0].embedding,
                "text": text.data[0].embedding,
                "model": image.model,
                "usage": image.usage.prompt_tokens,
                "wrong_model": wrong_model,
            }
        )
    )


if __name__ == "__main__":
    main()
