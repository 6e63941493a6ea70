//! The Jinja environment transformers renders chat templates in
//! (`transformers/utils/chat_template_utils.py`, `_cached_compile_jinja_template`),
//! rebuilt on minijinja so a checkpoint's released template renders here
//! exactly as it does there:
//!
//! - `trim_blocks` and `lstrip_blocks`, loop controls (`break`, `continue`);
//! - the `{% generation %}…{% endgeneration %}` block of its
//!   `AssistantTracker` extension, which renders its body (transformers only
//!   records where the body lands, for assistant masks; we need no masks);
//! - `raise_exception(message)` and `strftime_now(format)` as globals;
//! - its own `tojson` filter, Python's `json.dumps` with `ensure_ascii`,
//!   `indent`, `separators` and `sort_keys` (Jinja's built-in one escapes
//!   HTML characters, which transformers' does not);
//! - Python's string and dict methods (`strip()`, `split()`, `items()`, ...)
//!   from minijinja-contrib's pycompat;
//! - Python's printing: `{{ x }}` writes `True`, `False`, `None` and floats
//!   as `repr` does (`1e+16`, `1.5e-07`), and lists and dicts as `str` does
//!   (`['a', "it's", 1.0]`, `{'k': None}`); a tuple literal prints as a list
//!   (minijinja has no tuples).

use std::borrow::Cow;
use std::fmt::Write as _;

use minijinja::value::{Kwargs, Rest, Value, ValueKind, from_args};
use minijinja::{Environment, Error, ErrorKind};

/// A minijinja environment set up as transformers sets up jinja2, holding
/// `text` as the template `name`.
pub fn environment(name: &'static str, text: &str) -> Result<Environment<'static>, Error> {
    let mut env = Environment::new();
    env.set_trim_blocks(true);
    env.set_lstrip_blocks(true);
    env.set_unknown_method_callback(minijinja_contrib::pycompat::unknown_method_callback);
    env.add_function("raise_exception", raise_exception);
    env.add_function("strftime_now", strftime_now);
    env.add_filter("tojson", tojson);
    env.set_formatter(python_formatter);
    env.add_template_owned(name, rewrite_generation_blocks(text).into_owned())?;
    Ok(env)
}

/// How jinja2 prints a value: through Python's `str`, so booleans, None,
/// floats, lists and dicts read as Python writes them; strings and
/// everything else as minijinja does.
fn python_formatter(
    out: &mut minijinja::Output,
    state: &minijinja::State,
    value: &Value,
) -> Result<(), Error> {
    match value.kind() {
        ValueKind::Bool | ValueKind::None | ValueKind::Number | ValueKind::Seq | ValueKind::Map => {
            let mut text = String::new();
            py_repr(&mut text, value)?;
            out.write_str(&text).map_err(Error::from)
        }
        _ => minijinja::escape_formatter(out, state, value),
    }
}

/// Python's `repr` of a template value: scalars, strings, lists and dicts
/// (nested), others as minijinja prints them.
fn py_repr(out: &mut String, value: &Value) -> Result<(), Error> {
    match value.kind() {
        ValueKind::Bool => out.push_str(if value.is_true() { "True" } else { "False" }),
        ValueKind::None => out.push_str("None"),
        ValueKind::Number if !value.is_integer() => match f64::try_from(value.clone()) {
            Ok(f) => out.push_str(&py_float_repr(f)),
            Err(_) => out.push_str(&value.to_string()),
        },
        ValueKind::String => py_str_repr(out, value.as_str().unwrap_or_default()),
        ValueKind::Seq => {
            out.push('[');
            for (i, item) in value.try_iter()?.enumerate() {
                if i > 0 {
                    out.push_str(", ");
                }
                py_repr(out, &item)?;
            }
            out.push(']');
        }
        ValueKind::Map => {
            out.push('{');
            for (i, key) in value.try_iter()?.enumerate() {
                if i > 0 {
                    out.push_str(", ");
                }
                py_repr(out, &key)?;
                out.push_str(": ");
                py_repr(out, &value.get_item(&key)?)?;
            }
            out.push('}');
        }
        _ => out.push_str(&value.to_string()),
    }
    Ok(())
}

/// Python's `repr(str)`: single quotes unless the text holds a `'` and no
/// `"`; backslash escapes for the quote, `\\`, `\t`, `\n`, `\r`, and `\xNN`
/// / `\uNNNN` / `\UNNNNNNNN` for characters Python does not print (controls,
/// separators other than the space, format characters, private use;
/// unassigned code points, which need Unicode's tables, print as
/// themselves).
fn py_str_repr(out: &mut String, s: &str) {
    let quote = if s.contains('\'') && !s.contains('"') {
        '"'
    } else {
        '\''
    };
    out.push(quote);
    for c in s.chars() {
        match c {
            '\\' => out.push_str("\\\\"),
            '\t' => out.push_str("\\t"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            c if c == quote => {
                out.push('\\');
                out.push(c);
            }
            c if !py_printable(c) => {
                let n = c as u32;
                let _ = match n {
                    0..=0xff => write!(out, "\\x{n:02x}"),
                    0x100..=0xffff => write!(out, "\\u{n:04x}"),
                    _ => write!(out, "\\U{n:08x}"),
                };
            }
            c => out.push(c),
        }
    }
    out.push(quote);
}

/// `str.isprintable` for one character, without the unassigned code points
/// (see [`py_str_repr`]).
fn py_printable(c: char) -> bool {
    !matches!(c as u32,
        0x00..=0x1f | 0x7f..=0xa0 | 0xad
        | 0x600..=0x605 | 0x61c | 0x6dd | 0x70f | 0x890..=0x891 | 0x8e2 | 0x1680 | 0x180e
        | 0x2000..=0x200f | 0x2028..=0x202f | 0x205f..=0x2064 | 0x2066..=0x206f
        | 0x3000 | 0xd800..=0xf8ff | 0xfeff | 0xfff9..=0xfffb
        | 0x110bd | 0x110cd | 0x13430..=0x1343f | 0x1bca0..=0x1bca3 | 0x1d173..=0x1d17a
        | 0xe0001 | 0xe0020..=0xe007f | 0xf0000..=0x10ffff)
}

fn raise_exception(message: String) -> Result<String, Error> {
    Err(Error::new(ErrorKind::InvalidOperation, message))
}

/// `{% generation %}` and `{% endgeneration %}` become `{% if true %}` and
/// `{% endif %}`: a block tag that renders its body, with the same
/// whitespace control (`-`, `+`) and so the same `trim_blocks` and
/// `lstrip_blocks` behaviour as jinja2 gives the extension's tags.
/// Comments, `{{ … }}` expressions, string literals and `{% raw %}` blocks
/// are left alone.
pub fn rewrite_generation_blocks(text: &str) -> Cow<'_, str> {
    if !text.contains("generation") {
        return Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(open) = rest.find('{') {
        let (before, from) = rest.split_at(open);
        out.push_str(before);
        if let Some(body) = from.strip_prefix("{#") {
            let end = body.find("#}").map_or(body.len(), |e| e + 2);
            out.push_str(&from[..2 + end]);
            rest = &body[end..];
        } else if let Some(body) = from.strip_prefix("{{") {
            let end = tag_end(body, "}}").map_or(from.len(), |e| 2 + e);
            out.push_str(&from[..end]);
            rest = &from[end..];
        } else if let Some(body) = from.strip_prefix("{%") {
            let end = tag_end(body, "%}").map_or(from.len(), |e| 2 + e);
            let tag = &from[..end];
            match statement_name(tag) {
                Some((word, at)) if word == "generation" || word == "endgeneration" => {
                    out.push_str(&tag[..at]);
                    out.push_str(if word == "generation" {
                        "if true"
                    } else {
                        "endif"
                    });
                    out.push_str(&tag[at + word.len()..]);
                    rest = &from[end..];
                }
                Some(("raw", _)) => {
                    // Copy through the matching `{% endraw %}` untouched.
                    let body = &from[end..];
                    let stop = find_endraw(body).unwrap_or(body.len());
                    out.push_str(&from[..end + stop]);
                    rest = &body[stop..];
                }
                _ => {
                    out.push_str(tag);
                    rest = &from[end..];
                }
            }
        } else {
            out.push('{');
            rest = &from[1..];
        }
    }
    out.push_str(rest);
    Cow::Owned(out)
}

/// The byte just past `close` in `s`, skipping string literals.
fn tag_end(s: &str, close: &str) -> Option<usize> {
    let bytes = s.as_bytes();
    let mut i = 0;
    let mut quote = None;
    while i < bytes.len() {
        let b = bytes[i];
        match quote {
            Some(_) if b == b'\\' => i += 1,
            Some(q) if b == q => quote = None,
            Some(_) => {}
            None if b == b'\'' || b == b'"' => quote = Some(b),
            None if bytes[i..].starts_with(close.as_bytes()) => return Some(i + close.len()),
            None => {}
        }
        i += 1;
    }
    None
}

/// The statement word of a `{% … %}` tag and its byte offset in the tag.
fn statement_name(tag: &str) -> Option<(&str, usize)> {
    let inner = &tag[2..];
    let start = inner
        .char_indices()
        .find(|&(_, c)| !(c == '-' || c == '+' || c.is_whitespace()))?
        .0;
    let word = &inner[start..];
    let len = word
        .char_indices()
        .find(|&(_, c)| !(c.is_alphanumeric() || c == '_'))
        .map_or(word.len(), |(i, _)| i);
    Some((&word[..len], 2 + start))
}

/// Where the `{% endraw %}` tag closing a raw block starts in `body`.
fn find_endraw(body: &str) -> Option<usize> {
    let mut from = 0;
    while let Some(at) = body[from..].find("{%") {
        let start = from + at;
        let end = tag_end(&body[start + 2..], "%}").map_or(body.len(), |e| start + 2 + e);
        if matches!(statement_name(&body[start..end]), Some(("endraw", _))) {
            return Some(start);
        }
        from = end;
    }
    None
}

/// `datetime.now().strftime(format)`: the local time through the C
/// library's `strftime`, which CPython's also calls, plus Python's own
/// `%f` (microseconds).
fn strftime_now(format: String) -> Result<String, Error> {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_err(|e| Error::new(ErrorKind::InvalidOperation, e.to_string()))?;
    let format = expand_microseconds(&format, now.subsec_micros());
    let c_format = std::ffi::CString::new(format)
        .map_err(|_| Error::new(ErrorKind::InvalidOperation, "strftime_now: NUL in format"))?;
    let secs = libc::time_t::try_from(now.as_secs())
        .map_err(|_| Error::new(ErrorKind::InvalidOperation, "strftime_now: clock overflow"))?;
    // SAFETY: `tm` is a plain C struct that localtime_r fills in; a null
    // return (it failed) is checked before use.
    let mut tm: libc::tm = unsafe { std::mem::zeroed() };
    if unsafe { libc::localtime_r(&secs, &mut tm) }.is_null() {
        return Err(Error::new(
            ErrorKind::InvalidOperation,
            "strftime_now: no local time",
        ));
    }
    // strftime returns 0 when the buffer is too small (or the result is
    // empty); grow it a few times before taking an empty result.
    let mut size = 256usize;
    loop {
        let mut buf = vec![0u8; size];
        // SAFETY: `buf` holds `size` writable bytes, the format is
        // NUL-terminated and `tm` was filled by localtime_r.
        let n = unsafe {
            libc::strftime(
                buf.as_mut_ptr().cast::<libc::c_char>(),
                size,
                c_format.as_ptr(),
                &tm,
            )
        };
        if n > 0 || size >= 1 << 16 {
            buf.truncate(n);
            return String::from_utf8(buf).map_err(|e| {
                Error::new(ErrorKind::InvalidOperation, format!("strftime_now: {e}"))
            });
        }
        size *= 4;
    }
}

/// Python's `%f` (zero-padded microseconds), which C's strftime lacks;
/// `%%` stays for strftime.
fn expand_microseconds(format: &str, micros: u32) -> String {
    let mut out = String::with_capacity(format.len());
    let mut chars = format.chars();
    while let Some(c) = chars.next() {
        if c != '%' {
            out.push(c);
            continue;
        }
        match chars.next() {
            Some('f') => {
                let _ = write!(out, "{micros:06}");
            }
            Some(next) => {
                out.push('%');
                out.push(next);
            }
            None => out.push('%'),
        }
    }
    out
}

/// transformers' `tojson(x, ensure_ascii=False, indent=None,
/// separators=None, sort_keys=False)`, i.e. `json.dumps` with those
/// arguments, given positionally or by name.
fn tojson(value: &Value, args: Rest<Value>) -> Result<String, Error> {
    let (positional, kwargs): (&[Value], Kwargs) = from_args(&args)?;
    const NAMES: [&str; 4] = ["ensure_ascii", "indent", "separators", "sort_keys"];
    if positional.len() > NAMES.len() {
        return Err(Error::new(
            ErrorKind::TooManyArguments,
            "tojson takes at most 4 arguments",
        ));
    }
    let mut given: [Option<Value>; 4] = Default::default();
    for (slot, value) in given.iter_mut().zip(positional) {
        *slot = Some(value.clone());
    }
    for (slot, name) in given.iter_mut().zip(NAMES) {
        if let Some(value) = kwargs.get::<Option<Value>>(name)? {
            if slot.is_some() {
                return Err(Error::new(
                    ErrorKind::InvalidOperation,
                    format!("tojson got multiple values for argument '{name}'"),
                ));
            }
            *slot = Some(value);
        }
    }
    kwargs.assert_all_used()?;
    let [ensure_ascii, indent, separators, sort_keys] = given;
    let indent = match indent.filter(|v| !v.is_none()) {
        None => None,
        Some(v) if v.kind() == ValueKind::String => Some(v.as_str().unwrap_or("").to_string()),
        // Python: `' ' * indent` (a bool counts as 0 or 1, negatives as 0).
        Some(v) if v.kind() == ValueKind::Bool => Some(" ".repeat(usize::from(v.is_true()))),
        Some(v) => {
            let n = i64::try_from(v.clone()).map_err(|_| {
                Error::new(
                    ErrorKind::InvalidOperation,
                    format!(
                        "tojson: indent must be an int or a string, not {}",
                        v.kind()
                    ),
                )
            })?;
            Some(" ".repeat(usize::try_from(n).unwrap_or(0)))
        }
    };
    let (item_sep, key_sep) = match separators.filter(|v| !v.is_none()) {
        None if indent.is_some() => (",".to_string(), ": ".to_string()),
        None => (", ".to_string(), ": ".to_string()),
        Some(v) => {
            let parts: Vec<Value> = v.try_iter()?.collect();
            match parts.as_slice() {
                [a, b] if a.as_str().is_some() && b.as_str().is_some() => (
                    a.as_str().unwrap_or_default().to_string(),
                    b.as_str().unwrap_or_default().to_string(),
                ),
                _ => {
                    return Err(Error::new(
                        ErrorKind::InvalidOperation,
                        "tojson: separators must be a pair of strings",
                    ));
                }
            }
        }
    };
    let json = PyJson {
        ensure_ascii: ensure_ascii.is_some_and(|v| v.is_true()),
        indent,
        item_sep,
        key_sep,
        sort_keys: sort_keys.is_some_and(|v| v.is_true()),
    };
    let mut out = String::new();
    json.write(&mut out, value, 0)?;
    Ok(out)
}

/// Python's `json.dumps` settings.
struct PyJson {
    ensure_ascii: bool,
    indent: Option<String>,
    item_sep: String,
    key_sep: String,
    sort_keys: bool,
}

impl PyJson {
    fn write(&self, out: &mut String, value: &Value, level: usize) -> Result<(), Error> {
        match value.kind() {
            ValueKind::None => out.push_str("null"),
            ValueKind::Bool => out.push_str(if value.is_true() { "true" } else { "false" }),
            ValueKind::Number if value.is_integer() => out.push_str(&value.to_string()),
            ValueKind::Number => {
                let f = f64::try_from(value.clone())?;
                out.push_str(&py_float_repr(f));
            }
            ValueKind::String => self.write_str(out, value.as_str().unwrap_or_default()),
            ValueKind::Seq | ValueKind::Iterable => {
                let items: Vec<Value> = value.try_iter()?.collect();
                self.write_container(out, '[', ']', level, &items, |out, item, level| {
                    self.write(out, item, level)
                })?;
            }
            ValueKind::Map => {
                let mut entries = Vec::new();
                for key in value.try_iter()? {
                    let item = value.get_item(&key)?;
                    entries.push((self.key_text(&key)?, item));
                }
                if self.sort_keys {
                    entries.sort_by(|a, b| a.0.cmp(&b.0));
                }
                self.write_container(out, '{', '}', level, &entries, |out, (key, item), level| {
                    self.write_str(out, key);
                    out.push_str(&self.key_sep);
                    self.write(out, item, level)
                })?;
            }
            other => {
                return Err(Error::new(
                    ErrorKind::InvalidOperation,
                    format!("tojson: a value of type {other} is not JSON serializable"),
                ));
            }
        }
        Ok(())
    }

    fn write_container<T>(
        &self,
        out: &mut String,
        open: char,
        close: char,
        level: usize,
        items: &[T],
        mut each: impl FnMut(&mut String, &T, usize) -> Result<(), Error>,
    ) -> Result<(), Error> {
        out.push(open);
        if items.is_empty() {
            out.push(close);
            return Ok(());
        }
        let newline = |out: &mut String, level: usize| {
            if let Some(indent) = &self.indent {
                out.push('\n');
                for _ in 0..level {
                    out.push_str(indent);
                }
            }
        };
        newline(out, level + 1);
        for (i, item) in items.iter().enumerate() {
            if i > 0 {
                out.push_str(&self.item_sep);
                newline(out, level + 1);
            }
            each(out, item, level + 1)?;
        }
        newline(out, level);
        out.push(close);
        Ok(())
    }

    /// A dict key as `json.dumps` writes it: strings as they are, numbers,
    /// booleans and None as their JSON text.
    fn key_text(&self, key: &Value) -> Result<String, Error> {
        Ok(match key.kind() {
            ValueKind::String => key.as_str().unwrap_or_default().to_string(),
            ValueKind::None | ValueKind::Bool | ValueKind::Number => {
                let mut s = String::new();
                self.write(&mut s, key, 0)?;
                s
            }
            other => {
                return Err(Error::new(
                    ErrorKind::InvalidOperation,
                    format!("tojson: keys must be str, int, float, bool or None, not {other}"),
                ));
            }
        })
    }

    fn write_str(&self, out: &mut String, s: &str) {
        out.push('"');
        for c in s.chars() {
            match c {
                '"' => out.push_str("\\\""),
                '\\' => out.push_str("\\\\"),
                '\n' => out.push_str("\\n"),
                '\r' => out.push_str("\\r"),
                '\t' => out.push_str("\\t"),
                '\u{8}' => out.push_str("\\b"),
                '\u{c}' => out.push_str("\\f"),
                c if (c as u32) < 0x20 => {
                    let _ = write!(out, "\\u{:04x}", c as u32);
                }
                // ensure_ascii escapes everything outside ' '..='~'.
                c if self.ensure_ascii && !(' '..='~').contains(&c) => {
                    let mut units = [0u16; 2];
                    for unit in c.encode_utf16(&mut units) {
                        let _ = write!(out, "\\u{unit:04x}");
                    }
                }
                c => out.push(c),
            }
        }
        out.push('"');
    }
}

/// Python's `repr(float)`: the shortest digits that round-trip, in fixed
/// notation for decimal exponents -4..16 and `1e+16` style otherwise.
fn py_float_repr(f: f64) -> String {
    if f.is_nan() {
        return "NaN".into();
    }
    if f.is_infinite() {
        return if f > 0.0 { "Infinity" } else { "-Infinity" }.into();
    }
    let sign = if f.is_sign_negative() { "-" } else { "" };
    if f == 0.0 {
        return format!("{sign}0.0");
    }
    // Rust's `{:e}` gives the shortest round-trip digits too: "1.5e-5".
    let sci = format!("{:e}", f.abs());
    let (mantissa, exp) = sci.split_once('e').unwrap_or((&sci, "0"));
    let exp: i32 = exp.parse().unwrap_or(0);
    let digits: String = mantissa.chars().filter(|c| *c != '.').collect();
    if !(-4..16).contains(&exp) {
        let mantissa = if digits.len() == 1 {
            digits
        } else {
            format!("{}.{}", &digits[..1], &digits[1..])
        };
        let exp_sign = if exp < 0 { '-' } else { '+' };
        return format!("{sign}{mantissa}e{exp_sign}{:02}", exp.abs());
    }
    if exp < 0 {
        let zeros = "0".repeat((-exp - 1) as usize);
        return format!("{sign}0.{zeros}{digits}");
    }
    let int_len = exp as usize + 1;
    if digits.len() <= int_len {
        let zeros = "0".repeat(int_len - digits.len());
        format!("{sign}{digits}{zeros}.0")
    } else {
        format!("{sign}{}.{}", &digits[..int_len], &digits[int_len..])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn render(template: &str, ctx: Value) -> String {
        let env = environment("t", template).unwrap();
        env.get_template("t").unwrap().render(ctx).unwrap()
    }

    #[test]
    fn generation_blocks_render_their_body_with_jinja2_whitespace() {
        let t =
            "{% for m in messages %}{% generation %}\n  {{ m }}{% endgeneration %}\n|{% endfor %}";
        assert_eq!(
            render(t, minijinja::context! { messages => ["a", "b"] }),
            "  a|  b|"
        );
        // Whitespace control on the tags themselves is kept.
        assert_eq!(
            render(
                "x   {%- generation -%}   y   {%- endgeneration %}",
                minijinja::context! {}
            ),
            "xy"
        );
    }

    #[test]
    fn only_generation_statements_are_rewritten() {
        let t = "{# {% generation %} #}{{ '{% generation %}' }}{% raw %}{% generation %}{% endraw %}{% set generation = 1 %}{{ generation }}";
        assert_eq!(rewrite_generation_blocks(t), t);
        assert_eq!(
            render(t, minijinja::context! {}),
            "{% generation %}{% generation %}1"
        );
        assert_eq!(
            rewrite_generation_blocks("{%- generation +%}a{%endgeneration%}"),
            "{%- if true +%}a{%endif%}"
        );
    }

    #[test]
    fn py_float_repr_is_pythons() {
        for (f, want) in [
            (1.0, "1.0"),
            (0.1, "0.1"),
            (-2.5, "-2.5"),
            (1e16, "1e+16"),
            (1e15, "1000000000000000.0"),
            (1.5e-5, "1.5e-05"),
            (0.0001, "0.0001"),
            (123456789012345678.0, "1.2345678901234568e+17"),
            (1e100, "1e+100"),
            (-0.0, "-0.0"),
            (f64::NAN, "NaN"),
            (f64::NEG_INFINITY, "-Infinity"),
        ] {
            assert_eq!(py_float_repr(f), want, "{f}");
        }
    }

    #[test]
    fn microseconds_expand_and_percent_escapes_stay() {
        assert_eq!(
            expand_microseconds("%H:%M.%f %%f %", 42),
            "%H:%M.000042 %%f %"
        );
    }

    #[test]
    fn strftime_now_is_the_current_local_date() {
        let year = render("{{ strftime_now('%Y') }}", minijinja::context! {});
        let n: i32 = year.parse().unwrap();
        assert!((2024..3000).contains(&n), "{year}");
        assert_eq!(
            render("{{ strftime_now('%%') }}", minijinja::context! {}),
            "%"
        );
    }

    #[test]
    fn raise_exception_fails_the_render_with_its_message() {
        let env = environment("t", "{{ raise_exception('no system turns') }}").unwrap();
        let err = env.get_template("t").unwrap().render(()).unwrap_err();
        assert!(err.to_string().contains("no system turns"), "{err}");
    }

    #[test]
    fn loop_controls_work() {
        assert_eq!(
            render(
                "{% for i in range(9) %}{% if i == 1 %}{% continue %}{% endif %}{% if i == 4 %}{% break %}{% endif %}{{ i }}{% endfor %}",
                minijinja::context! {}
            ),
            "023"
        );
    }

    /// The expected text is what transformers 5.23's jinja2 environment
    /// (Python 3.11) renders for the same template and values.
    #[test]
    fn lists_and_dicts_print_as_python_does() {
        let ctx = Value::from_serialize(serde_json::json!({
            "a": ["x", "it's", "say \"hi\"", "both ' \"", "tab\tnl\n\\", "é☃", "\u{7}", "\u{a0}\u{200b}\u{e0001}"],
            "b": {"a": 1, "b": [1, {"c": null}], "t": false},
            "c": [1.0, 1e16, -0.0, 2],
            "d": [[]],
            "s": "plain 'text'",
        }));
        let out = render(
            "{{ a }}|{{ b }}|{{ c }}|{{ d }}|{{ [1, 2.5, none, true] }}|{{ {'k': 'v'} }}|{{ [] }}|{{ {} }}|{{ s }}",
            ctx,
        );
        assert_eq!(
            out,
            r#"['x', "it's", 'say "hi"', 'both \' "', 'tab\tnl\n\\', 'é☃', '\x07', '\xa0\u200b\U000e0001']|{'a': 1, 'b': [1, {'c': None}], 't': False}|[1.0, 1e+16, -0.0, 2]|[[]]|[1, 2.5, None, True]|{'k': 'v'}|[]|{}|plain 'text'"#
        );
    }
}
