"""
The vitas-hf browser app as a Hugging Face Space (the `app_file` of README.md's header): the same page as
`vitas-hf app`, with the shipped model. A Space sets `GRADIO_SERVER_NAME` and `GRADIO_SERVER_PORT`, which the app
listens on; run locally (`python app/app.py`) it serves http://127.0.0.1:7860.
"""

from vitas_hf.app.interface import launch

if __name__ == "__main__":
    launch()
