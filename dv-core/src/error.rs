//! The crate's error type: small, `Copy`, and `core::error::Error`.

use core::fmt;

/// Everything `dv-core` can refuse. Each variant names what was wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Error {
    /// A caller-provided buffer has the wrong length.
    BufferSize {
        /// Which buffer (e.g. `"cost"`).
        buffer: &'static str,
        /// The length the operation needs, in elements.
        expected: usize,
        /// The length it was given.
        actual: usize,
    },
    /// Sizes that cannot work together (zero, not a multiple of 4, levels ≠ `L` …).
    Dimensions(&'static str),
    /// A sampler configuration that is out of range or inconsistent.
    InvalidConfig(&'static str),
    /// A NaN or infinity where a finite number is required.
    NonFinite(&'static str),
    /// A replayed noise source ran out of recorded values.
    NoiseExhausted,
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::BufferSize {
                buffer,
                expected,
                actual,
            } => write!(f, "buffer `{buffer}` has {actual} elements, {expected} needed"),
            Error::Dimensions(what) => write!(f, "bad dimensions: {what}"),
            Error::InvalidConfig(what) => write!(f, "invalid sampler configuration: {what}"),
            Error::NonFinite(what) => write!(f, "non-finite value in {what}"),
            Error::NoiseExhausted => f.write_str("recorded noise exhausted"),
        }
    }
}

impl core::error::Error for Error {}

/// An error of the sampler: either `dv-core`'s own, or the aggregator's.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SampleError<E> {
    /// Raised by `dv-core` (sizes, configuration, noise).
    Core(Error),
    /// Raised by the [`Aggregator`](crate::sampler::Aggregator) implementation.
    Aggregator(E),
}

impl<E> From<Error> for SampleError<E> {
    fn from(e: Error) -> Self {
        SampleError::Core(e)
    }
}

impl<E: fmt::Display> fmt::Display for SampleError<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SampleError::Core(e) => e.fmt(f),
            SampleError::Aggregator(e) => write!(f, "aggregator failed: {e}"),
        }
    }
}

impl<E: fmt::Debug + fmt::Display> core::error::Error for SampleError<E> {}

/// Checks a buffer length, naming the buffer in the error ([`Error::BufferSize`]).
pub fn check_len(buffer: &'static str, actual: usize, expected: usize) -> Result<(), Error> {
    if actual == expected {
        Ok(())
    } else {
        Err(Error::BufferSize {
            buffer,
            expected,
            actual,
        })
    }
}
