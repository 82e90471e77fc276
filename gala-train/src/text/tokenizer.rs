//! open_clip's `SimpleTokenizer` (the OpenAI CLIP BPE): clean, split, byte-level BPE.
//!
//! Steps, in open_clip's order: the ftfy fixes listed in `docs/text.md` (HTML entities
//! when the text has no `<`, terminal escapes, Latin ligatures, full/half width, curly quotes, control
//! characters), `html.unescape` twice, whitespace runs → one space, trim, lowercase; then
//! the pattern `<start_of_text>|<end_of_text>|'s|'t|'re|'ve|'m|'ll|'d|\p{L}+|\p{N}|[^\s\p{L}\p{N}]+`
//! splits words, each word's UTF-8 bytes go through GPT-2's byte→character map, and BPE
//! merges them by rank with `</w>` on the last symbol.
//!
//! The merges (`clip_merges.txt.gz`, the first 48,894 of open_clip's
//! `bpe_simple_vocab_16e6.txt.gz`, MIT, © OpenAI) and the HTML5 entity table
//! (`html5_entities.txt.gz`, Python's `html.entities.html5`) are compiled in.

use super::unicode_classes::{FTFY_CHAR_MAP, LETTER, NUMBER, SPACE};
use crate::{Error, Result};
use std::collections::HashMap;
use std::io::Read;

/// Id of `<start_of_text>`.
pub const SOT: u32 = 49406;
/// Id of `<end_of_text>`.
pub const EOT: u32 = 49407;
/// Vocabulary size (256 bytes, 256 bytes with `</w>`, 48,894 merges, 2 specials).
pub const VOCAB: usize = 49408;
/// Tokens per sequence in CLIP, SOT and EOT included.
pub const CONTEXT: usize = 77;
const N_MERGES: usize = 48_894;

static MERGES_GZ: &[u8] = include_bytes!("clip_merges.txt.gz");
static ENTITIES_GZ: &[u8] = include_bytes!("html5_entities.txt.gz");

fn gunzip(bytes: &[u8]) -> Result<String> {
    let mut s = String::new();
    flate2::read::GzDecoder::new(bytes)
        .read_to_string(&mut s)
        .map_err(|e| Error::invalid(format!("built-in tokenizer data: {e}")))?;
    Ok(s)
}

/// GPT-2's reversible byte → printable character map, as open_clip's `bytes_to_unicode`.
/// Returned in vocabulary order: `(byte, char)`.
fn bytes_to_unicode() -> Vec<(u8, char)> {
    let mut bs: Vec<u32> = (b'!' as u32..=b'~' as u32)
        .chain(0xA1..=0xAC)
        .chain(0xAE..=0xFF)
        .collect();
    let mut cs = bs.clone();
    let mut n = 0;
    for b in 0..256u32 {
        if !bs.contains(&b) {
            bs.push(b);
            cs.push(256 + n);
            n += 1;
        }
    }
    bs.iter()
        .zip(&cs)
        .map(|(&b, &c)| (b as u8, char::from_u32(c).expect("below 512")))
        .collect()
}

/// The CLIP tokenizer. Build once with [`Tokenizer::new`] (decompresses ~1 MB of merges).
pub struct Tokenizer {
    /// Vocabulary id of each byte, no `</w>` (add 256 for the `</w>` form).
    byte_id: [u32; 256],
    /// `(left, right)` → `(rank, merged id)`.
    merges: HashMap<(u32, u32), (u32, u32)>,
    /// Special tokens by text.
    encoder_special: [(&'static str, u32); 2],
    entities: HashMap<String, String>,
    charrefs: HashMap<u32, char>,
}

impl Tokenizer {
    /// Loads the compiled-in merges and entity table.
    pub fn new() -> Result<Self> {
        let b2u = bytes_to_unicode();
        let mut vocab: HashMap<String, u32> = HashMap::with_capacity(VOCAB);
        let mut byte_id = [0u32; 256];
        for (i, &(b, c)) in b2u.iter().enumerate() {
            byte_id[b as usize] = i as u32;
            vocab.insert(c.to_string(), i as u32);
            vocab.insert(format!("{c}</w>"), (i + 256) as u32);
        }
        let text = gunzip(MERGES_GZ)?;
        let mut merges = HashMap::with_capacity(N_MERGES);
        for (rank, line) in text.split('\n').skip(1).take(N_MERGES).enumerate() {
            let bad = || Error::invalid(format!("built-in merges: bad line {}", rank + 2));
            let (a, b) = line.split_once(' ').ok_or_else(bad)?;
            let id = (512 + rank) as u32;
            let (ia, ib) = (
                *vocab.get(a).ok_or_else(bad)?,
                *vocab.get(b).ok_or_else(bad)?,
            );
            merges.insert((ia, ib), (rank as u32, id));
            vocab.insert(format!("{a}{b}"), id);
        }
        if merges.len() != N_MERGES {
            return Err(Error::invalid("built-in merges: too few lines"));
        }
        let mut entities = HashMap::new();
        let mut charrefs = HashMap::new();
        for line in gunzip(ENTITIES_GZ)?.lines() {
            let Some((name, val)) = line.split_once('\t') else {
                continue;
            };
            let chars: String = val
                .split(',')
                .filter_map(|h| u32::from_str_radix(h, 16).ok().and_then(char::from_u32))
                .collect();
            if let Some(num) = name.strip_prefix('#') {
                if let (Ok(n), Some(c)) = (u32::from_str_radix(num, 16), chars.chars().next()) {
                    charrefs.insert(n, c);
                }
            } else {
                entities.insert(name.to_string(), chars);
            }
        }
        Ok(Tokenizer {
            byte_id,
            merges,
            encoder_special: [("<start_of_text>", SOT), ("<end_of_text>", EOT)],
            entities,
            charrefs,
        })
    }

    /// open_clip's `tokenize` for one text, without padding: `[SOT, …, EOT]`, cut to
    /// `context` tokens with EOT last.
    pub fn tokenize(&self, text: &str, context: usize) -> Vec<u32> {
        let mut ids = vec![SOT];
        ids.extend(self.encode(text));
        ids.push(EOT);
        if ids.len() > context.max(2) {
            ids.truncate(context.max(2));
            *ids.last_mut().expect("non-empty") = EOT;
        }
        ids
    }

    /// BPE ids of `text` (open_clip's `encode`: no SOT/EOT, no truncation).
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let text = self.clean(text);
        let mut out = Vec::new();
        for word in split_words(&text) {
            if let Some(&(_, id)) = self.encoder_special.iter().find(|(s, _)| *s == word) {
                out.push(id);
                continue;
            }
            self.bpe(word.as_bytes(), &mut out);
        }
        out
    }

    /// `whitespace_clean(basic_clean(text)).lower()`.
    pub fn clean(&self, text: &str) -> String {
        let mut t = text.to_string();
        // ftfy's `unescape_html="auto"`: only when the text has no '<', and only `&…;`.
        if !t.contains('<') {
            t = self.unescape(&t, true);
        }
        let t = remove_terminal_escapes(&t);
        let t: String = t
            .chars()
            .flat_map(|c| {
                let rep = FTFY_CHAR_MAP
                    .binary_search_by_key(&(c as u32), |&(k, _)| k)
                    .ok()
                    .map(|i| FTFY_CHAR_MAP[i].1);
                let mut buf = [0u8; 4];
                let s: String = rep.unwrap_or_else(|| c.encode_utf8(&mut buf)).to_string();
                s.chars().collect::<Vec<_>>()
            })
            .collect();
        let t = self.unescape(&self.unescape(&t, false), false);
        let mut out = String::with_capacity(t.len());
        for (i, w) in t.split(is_space).filter(|w| !w.is_empty()).enumerate() {
            if i > 0 {
                out.push(' ');
            }
            out.push_str(w);
        }
        // Python's str.strip removes a few characters regex's \s does not (U+1C..U+1F).
        out.trim_matches(|c: char| c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c))
            .to_lowercase()
    }

    /// Python's `html.unescape` (`ftfy_style`: only `&[#0-9A-Za-z]{1,24};`, html5 names).
    fn unescape(&self, s: &str, ftfy_style: bool) -> String {
        if !s.contains('&') {
            return s.to_string();
        }
        let mut out = String::with_capacity(s.len());
        let mut rest = s;
        while let Some(p) = rest.find('&') {
            out.push_str(&rest[..p]);
            let tail = &rest[p + 1..];
            let (rep, used) = if ftfy_style {
                self.ftfy_ref(tail)
            } else {
                self.charref(tail)
            };
            match rep {
                Some(r) => {
                    out.push_str(&r);
                    rest = &tail[used..];
                }
                None => {
                    out.push('&');
                    rest = tail;
                }
            }
        }
        out.push_str(rest);
        out
    }

    fn ftfy_ref(&self, tail: &str) -> (Option<String>, usize) {
        let body: String = tail
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '#')
            .collect();
        let ok_shape = {
            let b = body.strip_prefix('#').unwrap_or(&body);
            !b.is_empty() && b.len() <= 24 && b.chars().all(|c| c.is_ascii_alphanumeric())
        };
        if !ok_shape || !tail[body.len()..].starts_with(';') {
            return (None, 0);
        }
        let name = format!("{body};");
        if let Some(v) = self.entities.get(&name) {
            return (Some(v.clone()), name.len());
        }
        if body.starts_with('#') {
            let (rep, used) = self.charref(tail);
            if used == name.len() {
                return (rep, used);
            }
        }
        (None, 0)
    }

    /// One `html.unescape` reference after `&`: `(replacement, bytes consumed)`.
    fn charref(&self, tail: &str) -> (Option<String>, usize) {
        let b = tail.as_bytes();
        if b.first() == Some(&b'#') {
            let hex = matches!(b.get(1), Some(b'x' | b'X'));
            let start = if hex { 2 } else { 1 };
            let digits = b[start..]
                .iter()
                .take_while(|c| {
                    if hex {
                        c.is_ascii_hexdigit()
                    } else {
                        c.is_ascii_digit()
                    }
                })
                .count();
            if digits == 0 {
                return (None, 0);
            }
            let mut used = start + digits;
            let num = u128::from_str_radix(&tail[start..used], if hex { 16 } else { 10 })
                .unwrap_or(u128::MAX);
            if b.get(used) == Some(&b';') {
                used += 1;
            }
            let rep = if let Some(c) = u32::try_from(num).ok().and_then(|n| self.charrefs.get(&n)) {
                c.to_string()
            } else if (0xD800..=0xDFFF).contains(&num) || num > 0x10FFFF {
                "\u{FFFD}".into()
            } else if invalid_codepoint(num as u32) {
                String::new()
            } else {
                char::from_u32(num as u32)
                    .map(String::from)
                    .unwrap_or_default()
            };
            return (Some(rep), used);
        }
        // Named: `[^\t\n\f <&#;]{1,32};?`, the longest known prefix wins.
        let mut end = 0;
        for (n, (i, c)) in tail.char_indices().enumerate() {
            if matches!(c, '\t' | '\n' | '\x0c' | ' ' | '<' | '&' | '#' | ';') || n >= 32 {
                break;
            }
            end = i + c.len_utf8();
        }
        if end == 0 {
            return (None, 0);
        }
        let semi = tail[end..].starts_with(';');
        let full = &tail[..end + semi as usize];
        if let Some(v) = self.entities.get(full) {
            return (Some(v.clone()), full.len());
        }
        let chars: Vec<usize> = full.char_indices().map(|(i, _)| i).collect();
        for k in (2..chars.len()).rev() {
            if let Some(v) = self.entities.get(&full[..chars[k]]) {
                return (Some(v.clone()), chars[k]);
            }
        }
        (None, 0)
    }

    fn bpe(&self, word: &[u8], out: &mut Vec<u32>) {
        let mut w: Vec<u32> = word.iter().map(|&b| self.byte_id[b as usize]).collect();
        if let Some(l) = w.last_mut() {
            *l += 256;
        }
        while w.len() > 1 {
            let best = w
                .windows(2)
                .filter_map(|p| {
                    self.merges
                        .get(&(p[0], p[1]))
                        .map(|&(r, id)| (r, p[0], p[1], id))
                })
                .min();
            let Some((_, a, b, id)) = best else { break };
            let mut next = Vec::with_capacity(w.len());
            let mut i = 0;
            while i < w.len() {
                if i + 1 < w.len() && w[i] == a && w[i + 1] == b {
                    next.push(id);
                    i += 2;
                } else {
                    next.push(w[i]);
                    i += 1;
                }
            }
            w = next;
        }
        out.extend(w);
    }
}

/// ftfy's `remove_terminal_escapes`: drops `ESC [ (digits|;)* letter`.
fn remove_terminal_escapes(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(p) = rest.find("\u{1b}[") {
        out.push_str(&rest[..p]);
        let tail = &rest[p + 2..];
        let params = tail
            .find(|c: char| !(c.is_ascii_digit() || c == ';'))
            .unwrap_or(tail.len());
        match tail[params..].chars().next() {
            Some(c) if c.is_ascii_alphabetic() => rest = &tail[params + 1..],
            _ => {
                out.push_str("\u{1b}[");
                rest = tail;
            }
        }
    }
    out.push_str(rest);
    out
}

fn invalid_codepoint(n: u32) -> bool {
    matches!(n, 0x1..=0x8 | 0xB | 0xE..=0x1F | 0x7F..=0x9F | 0xFDD0..=0xFDEF)
        || n & 0xFFFE == 0xFFFE
}

fn in_ranges(table: &[(u32, u32)], c: char) -> bool {
    let c = c as u32;
    table
        .binary_search_by(|&(a, b)| {
            if b < c {
                std::cmp::Ordering::Less
            } else if a > c {
                std::cmp::Ordering::Greater
            } else {
                std::cmp::Ordering::Equal
            }
        })
        .is_ok()
}

fn is_letter(c: char) -> bool {
    in_ranges(&LETTER, c)
}
fn is_number(c: char) -> bool {
    in_ranges(&NUMBER, c)
}
fn is_space(c: char) -> bool {
    in_ranges(&SPACE, c)
}

/// The word pattern's matches, left to right (`re.findall`).
fn split_words(text: &str) -> Vec<&str> {
    const CONTRACTIONS: [&str; 7] = ["'s", "'t", "'re", "'ve", "'m", "'ll", "'d"];
    let mut out = Vec::new();
    let mut i = 0;
    while i < text.len() {
        let rest = &text[i..];
        let c = rest.chars().next().expect("not at end");
        let len = if let Some(s) = ["<start_of_text>", "<end_of_text>"]
            .iter()
            .chain(CONTRACTIONS.iter())
            .find(|s| rest.starts_with(**s))
        {
            s.len()
        } else if is_letter(c) {
            rest.find(|c: char| !is_letter(c)).unwrap_or(rest.len())
        } else if is_number(c) {
            c.len_utf8()
        } else if is_space(c) {
            i += c.len_utf8();
            continue;
        } else {
            rest.find(|c: char| is_space(c) || is_letter(c) || is_number(c))
                .unwrap_or(rest.len())
        };
        out.push(&rest[..len]);
        i += len;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn basic_words() {
        let t = Tokenizer::new().unwrap();
        // "a photo of a cat" with open_clip 2.20.0.
        assert_eq!(t.tokenize("", 77), vec![SOT, EOT]);
        assert_eq!(split_words("it's 12x"), vec!["it", "'s", "1", "2", "x"]);
    }
}
