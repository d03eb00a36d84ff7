//! Certificates made in a test: a [`TestCa`] that signs server and client certificates for the
//! TLS and mutual-TLS tests (in-process farms and the `sylva` binary's walkthrough alike).

use rcgen::{BasicConstraints, Certificate, CertificateParams, IsCa, KeyPair};

/// A certificate authority made for one test.
pub struct TestCa {
    cert: Certificate,
    key: KeyPair,
}

impl TestCa {
    /// A fresh self-signed CA.
    pub fn new() -> anyhow::Result<Self> {
        let key = KeyPair::generate()?;
        let mut params = CertificateParams::new(Vec::<String>::new())?;
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        let cert = params.self_signed(&key)?;
        Ok(Self { cert, key })
    }

    /// A certificate for `names` (DNS names or IP addresses) signed by this CA:
    /// `(PEM certificate, PEM key)`.
    pub fn issue(&self, names: &[&str]) -> anyhow::Result<(Vec<u8>, Vec<u8>)> {
        let key = KeyPair::generate()?;
        let params =
            CertificateParams::new(names.iter().map(|n| n.to_string()).collect::<Vec<_>>())?;
        let cert = params.signed_by(&key, &self.cert, &self.key)?;
        Ok((cert.pem().into_bytes(), key.serialize_pem().into_bytes()))
    }

    /// The CA's certificate, PEM.
    pub fn pem(&self) -> Vec<u8> {
        self.cert.pem().into_bytes()
    }
}
