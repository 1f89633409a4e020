//! The error of the products layer. The CLI's messages are its users' interface (and its tests
//! check them), so a product error is a chain of the same shape `anyhow` gave the CLI: what was
//! being done ("writing {path}", "replaying {recording}") above the cause it failed on, each
//! cause reachable through [`std::error::Error::source`]. The CLI turns it into an
//! `anyhow::Error` and prints the chain unchanged; a batch can print or store it the same way.

use std::error::Error as StdError;
use std::fmt::Display;

/// A cause of any type, kept with its own chain of sources.
pub type BoxError = Box<dyn StdError + Send + Sync + 'static>;

/// Why writing the products failed.
#[derive(Debug, thiserror::Error)]
pub enum ProductError {
    /// What was being done when `source` failed: "writing {path}", "replaying {recording}".
    #[error("{context}")]
    Context {
        /// What was being done.
        context: String,
        /// Why it failed.
        #[source]
        source: BoxError,
    },
    /// A refusal or a failure found by the products layer itself (no cause below it).
    #[error("{0}")]
    Message(String),
    /// A cause passed on without context of its own (its message is the error's).
    #[error(transparent)]
    Other(BoxError),
}

impl ProductError {
    /// An error of `message` alone.
    pub fn msg(message: impl Display) -> ProductError {
        ProductError::Message(message.to_string())
    }

    /// The error and its causes on one line, `: ` between them (as `anyhow` prints `{:#}`).
    pub fn full_text(&self) -> String {
        let mut s = self.to_string();
        let mut cause = self.source();
        while let Some(c) = cause {
            s.push_str(": ");
            s.push_str(&c.to_string());
            cause = c.source();
        }
        s
    }
}

macro_rules! passed_on {
    ($($t:ty),* $(,)?) => {$(
        impl From<$t> for ProductError {
            fn from(e: $t) -> ProductError {
                ProductError::Other(Box::new(e))
            }
        }
    )*};
}

passed_on!(
    std::io::Error,
    crate::io::IoError,
    crate::io::columnar::ColumnarError,
    crate::io::table::TableError,
    crate::replay::ReplayError,
);

/// `anyhow`-like context on results and options: the message of what was being done goes above
/// the cause.
pub trait Context<T> {
    /// `context` above the error.
    fn context<C: Display>(self, context: C) -> Result<T, ProductError>;
    /// The context of `f()` above the error, `f` called only on an error.
    fn with_context<C: Display, F: FnOnce() -> C>(self, f: F) -> Result<T, ProductError>;
}

impl<T, E: Into<BoxError>> Context<T> for Result<T, E> {
    fn context<C: Display>(self, context: C) -> Result<T, ProductError> {
        self.map_err(|e| ProductError::Context {
            context: context.to_string(),
            source: e.into(),
        })
    }

    fn with_context<C: Display, F: FnOnce() -> C>(self, f: F) -> Result<T, ProductError> {
        self.map_err(|e| ProductError::Context {
            context: f().to_string(),
            source: e.into(),
        })
    }
}

impl<T> Context<T> for Option<T> {
    fn context<C: Display>(self, context: C) -> Result<T, ProductError> {
        self.ok_or_else(|| ProductError::msg(context))
    }

    fn with_context<C: Display, F: FnOnce() -> C>(self, f: F) -> Result<T, ProductError> {
        self.ok_or_else(|| ProductError::msg(f()))
    }
}

/// Returns a [`ProductError::Message`] made by `format!`.
macro_rules! bail {
    ($($arg:tt)*) => {
        return Err($crate::products::error::ProductError::msg(format!($($arg)*)))
    };
}
pub(crate) use bail;

/// Result of the products layer.
pub type Result<T, E = ProductError> = std::result::Result<T, E>;
