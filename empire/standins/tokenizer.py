"""A planner tokenizer built offline with `tokenizers` (tiny planners: tests and the demo).

The paper's planner uses PaliGemma-2's Gemma tokenizer, loaded with its checkpoint. A tiny,
random-initialised planner needs a tokenizer too, and nothing can be downloaded: this one is a
byte-level BPE trained on caption and `<cot>` plan text, wrapped as a transformers
`PreTrainedTokenizerFast`, so it saves and loads through the same `from_pretrained` code.
Byte-level BPE decodes every string back exactly, whatever it was trained on. Merges may span
words (no regex pre-split) up to `max_token_chars`, so a plan takes about as many tokens as a
Gemma tokenization of it would (a 5-step plan: tens of tokens, within the 96-token limit).
"""

from __future__ import annotations

from collections.abc import Iterable

from empire.models.processor import IMAGE_TOKEN  # PaliGemmaConfig needs an image token id

SPECIAL_TOKENS = {"pad_token": "<pad>", "eos_token": "<eos>", "bos_token": "<bos>", "unk_token": "<unk>"}


def build_plan_tokenizer(corpus: Iterable[str], vocab_size: int, max_token_chars: int = 12):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    tok.decoder = decoders.ByteLevel()
    specials = [*SPECIAL_TOKENS.values(), IMAGE_TOKEN]
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=specials, show_progress=False, max_token_length=max_token_chars,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(list(corpus), trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok, **SPECIAL_TOKENS,
                                   additional_special_tokens=[IMAGE_TOKEN])
