"""vlmagent: vision-language models as PPO policies in image+text gridworlds."""

__version__ = "0.2.0"
