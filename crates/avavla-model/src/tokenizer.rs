//! Instruction tokenisation with the HF `tokenizers` crate, from the `tokenizer.json` kept
//! in a checkpoint directory (a real Llama / Qwen tokenizer works as is). For the presets
//! trained from scratch a word-level tokenizer is built over the instruction vocabulary.
//!
//! The prompt is OpenVLA's: `In: What action should the robot take to {instruction}?\nOut:`
//! with the instruction lowercased. BOS / EOS are added by the sequence assembly, not here.

use std::path::Path;

use tokenizers::models::wordlevel::WordLevel;
use tokenizers::normalizers::Lowercase;
use tokenizers::pre_tokenizers::whitespace::Whitespace;
use tokenizers::{OffsetReferential, OffsetType, PreTokenizedString, PreTokenizer, Tokenizer};

use crate::error::{ModelError, Result};

/// Special tokens of the word-level tokenizers we build; ids 0..4 in this order.
const WORD_LEVEL_SPECIALS: [&str; 4] = ["<pad>", "<s>", "</s>", "<unk>"];

/// Words of the prompt template, always in a built vocabulary.
const TEMPLATE: &str = "In: What action should the robot take to ?\nOut:";

pub fn prompt(instruction: &str) -> String {
    format!(
        "In: What action should the robot take to {}?\nOut:",
        instruction.trim().to_lowercase()
    )
}

#[derive(Clone)]
pub struct PromptTokenizer {
    inner: Tokenizer,
    pub bos: u32,
    pub eos: u32,
    pub pad: u32,
    /// See [`crate::config::ProcessorConfig::prompt_suffix_token`].
    suffix: Option<u32>,
}

impl std::fmt::Debug for PromptTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PromptTokenizer(vocab {})", self.vocab_size())
    }
}

impl PromptTokenizer {
    /// A word-level tokenizer over `words` plus the prompt template (lowercased,
    /// split on whitespace and punctuation; anything else maps to `<unk>`).
    pub fn word_level<'a>(words: impl IntoIterator<Item = &'a str>) -> Result<Self> {
        let mut vocab = ahash::AHashMap::new();
        for s in WORD_LEVEL_SPECIALS {
            let id = vocab.len() as u32;
            vocab.insert(s.to_string(), id);
        }
        for text in std::iter::once(TEMPLATE).chain(words) {
            for word in pre_tokenize(text)? {
                let id = vocab.len() as u32;
                vocab.entry(word).or_insert(id);
            }
        }
        let model = WordLevel::builder()
            .vocab(vocab)
            .unk_token("<unk>".to_string())
            .build()
            .map_err(|e| ModelError::Tokenizer(e.to_string()))?;
        let mut inner = Tokenizer::new(model);
        inner
            .with_normalizer(Some(Lowercase))
            .map_err(|e| ModelError::Tokenizer(e.to_string()))?;
        inner.with_pre_tokenizer(Some(Whitespace {}));
        Self::from_tokenizer(inner, "built word-level tokenizer")
    }

    pub fn from_file(path: &Path) -> Result<Self> {
        let inner = Tokenizer::from_file(path)
            .map_err(|e| ModelError::Tokenizer(format!("{}: {e}", path.display())))?;
        Self::from_tokenizer(inner, &path.display().to_string())
    }

    fn from_tokenizer(inner: Tokenizer, origin: &str) -> Result<Self> {
        let find = |names: &[&str]| names.iter().find_map(|n| inner.token_to_id(n));
        let missing = |what: &str| {
            ModelError::Tokenizer(format!("{origin}: no {what} token found in the vocabulary"))
        };
        let bos = find(&["<s>", "<|im_start|>", "<|endoftext|>"]).ok_or_else(|| missing("BOS"))?;
        let eos = find(&["</s>", "<|im_end|>", "<|endoftext|>"]).ok_or_else(|| missing("EOS"))?;
        let pad = find(&["<pad>", "<PAD>", "<|endoftext|>"]).unwrap_or(eos);
        Ok(Self {
            inner,
            bos,
            eos,
            pad,
            suffix: None,
        })
    }

    /// The same tokenizer, ending every prompt with `suffix` (see
    /// [`crate::config::ProcessorConfig::prompt_suffix_token`]).
    pub fn with_prompt_suffix(self, suffix: Option<u32>) -> Self {
        Self { suffix, ..self }
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        self.inner
            .save(path, true)
            .map_err(|e| ModelError::Tokenizer(format!("{}: {e}", path.display())))
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Token ids of the OpenVLA prompt for `instruction` (no BOS / EOS), with the prompt
    /// suffix when there is one.
    pub fn encode_instruction(&self, instruction: &str) -> Result<Vec<u32>> {
        if instruction.trim().is_empty() {
            return Err(ModelError::Observation("instruction is empty".to_string()));
        }
        let enc = self
            .inner
            .encode(prompt(instruction), false)
            .map_err(|e| ModelError::Tokenizer(e.to_string()))?;
        let mut ids = enc.get_ids().to_vec();
        if let Some(id) = self.suffix.filter(|&id| ids.last() != Some(&id)) {
            ids.push(id);
        }
        Ok(ids)
    }
}

/// The words the word-level model sees: lowercased, split like [`Whitespace`] does.
fn pre_tokenize(text: &str) -> Result<Vec<String>> {
    let lower = text.to_lowercase();
    let mut pts = PreTokenizedString::from(lower.as_str());
    Whitespace {}
        .pre_tokenize(&mut pts)
        .map_err(|e| ModelError::Tokenizer(e.to_string()))?;
    Ok(pts
        .get_splits(OffsetReferential::Original, OffsetType::Byte)
        .into_iter()
        .map(|(s, _, _)| s.to_string())
        .collect())
}
