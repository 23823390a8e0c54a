//! The daemon's side of robot authentication: its static X25519 key pair (`daemon.key` in the
//! data directory) and the robots' MAC keys derived from it, each computed once and kept here.
//!
//! What the daemon knows of a robot is its verifier, the public key derived from the robot's
//! credential; with its own secret key it derives the key K the robot's process derives from the
//! credential and the daemon's public key, and checks every change's tag against it
//! (docs/PROTOCOL.md §5). Neither the credential nor K is ever stored, sent or logged.

use super::store::StoreError;
use poe_calib_proto::wire::{DaemonSecret, MacKey, PublicKey};
use std::collections::HashMap;
use std::path::Path;

/// The key file in the data directory: the daemon's 32-byte X25519 secret, raw, mode 0600.
pub(super) const KEY_FILE: &str = "daemon.key";

/// The daemon's key pair and the robots' MAC keys.
pub(super) struct Keys {
    secret: DaemonSecret,
    public: PublicKey,
    /// By robot name: the verifier the key was derived from (a robot registered again under
    /// another verifier gets a new one), and the key (`None`: the verifier gives none).
    macs: HashMap<String, (PublicKey, Option<MacKey>)>,
}

impl Keys {
    /// The key pair of the data directory `dir`, made (and written atomically, mode 0600) at the
    /// first start. A key file that is not 32 bytes is replaced by a new key: nothing depends on
    /// the old one for long, since clients take the daemon's public key from every `Welcome`.
    pub(super) fn load(dir: &Path) -> Result<Keys, StoreError> {
        let path = dir.join(KEY_FILE);
        let io = |source| StoreError::Io {
            file: path.display().to_string(),
            source,
        };
        let secret = match std::fs::read(&path) {
            Ok(b) if b.len() == 32 => {
                #[cfg(unix)]
                {
                    use std::os::unix::fs::PermissionsExt;
                    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))
                        .map_err(io)?;
                }
                Some(DaemonSecret::from_bytes(b.try_into().expect("32 bytes")))
            }
            Ok(b) => {
                tracing::warn!(
                    file = %path.display(),
                    bytes = b.len(),
                    "the daemon's key file is not 32 bytes; making a new key"
                );
                None
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(io(e)),
        };
        let secret = match secret {
            Some(s) => s,
            None => {
                let s = DaemonSecret::random();
                poe_calib_proto::formats::write_atomic_private(&path, s.to_bytes()).map_err(
                    |e| StoreError::Corrupt {
                        file: path.display().to_string(),
                        reason: e.to_string(),
                    },
                )?;
                s
            }
        };
        let public = secret.public();
        tracing::info!(key = %public, "daemon key");
        Ok(Keys {
            secret,
            public,
            macs: HashMap::new(),
        })
    }

    /// The daemon's public key, for every `Welcome`.
    pub(super) fn public(&self) -> PublicKey {
        self.public
    }

    /// Whether `verifier` gives a MAC key (not a low-order point, whose "shared" secret everyone
    /// knows). Computed afresh: registrations are rare, and nothing unregistered is cached.
    pub(super) fn usable(&self, verifier: &PublicKey) -> bool {
        self.secret.mac_key(verifier).is_some()
    }

    /// The MAC key of `robot`, registered with `verifier`: derived at its first use and kept.
    pub(super) fn mac(&mut self, robot: &str, verifier: &PublicKey) -> Option<&MacKey> {
        let fresh = self.macs.get(robot).is_none_or(|(v, _)| v != verifier);
        if fresh {
            let key = self.secret.mac_key(verifier);
            self.macs.insert(robot.to_string(), (*verifier, key));
        }
        self.macs.get(robot).and_then(|(_, k)| k.as_ref())
    }

    /// Forgets a removed robot's key.
    pub(super) fn forget(&mut self, robot: &str) {
        self.macs.remove(robot);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use poe_calib_proto::wire::Credential;

    #[test]
    fn the_key_is_made_once_private_and_agrees_with_the_robots() {
        let dir = tempfile::tempdir().unwrap();
        let a = Keys::load(dir.path()).unwrap();
        let path = dir.path().join(KEY_FILE);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&path).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o600);
        }
        let mut b = Keys::load(dir.path()).unwrap();
        assert_eq!(a.public(), b.public(), "the same key at the next start");
        let cred = Credential::random();
        let session = [3; 16];
        let mut h = poe_calib_proto::wire::BatchHeader::new("r1", 6, 1, 0);
        h.sign(&cred.mac_key(&b.public()).unwrap(), &session, 9, &[]);
        let k = b.mac("r1", &cred.verifier()).unwrap();
        assert!(k.verify_batch(&session, 9, &h, &[]));
        // Another verifier under the same name gets its own key.
        let other = Credential::random().verifier();
        assert!(!b
            .mac("r1", &other)
            .unwrap()
            .verify_batch(&session, 9, &h, &[]));
        assert!(!b.usable(&PublicKey([0; 32])));
        assert!(b.mac("low", &PublicKey([0; 32])).is_none());
        // A damaged key file is replaced.
        std::fs::write(&path, b"short").unwrap();
        let c = Keys::load(dir.path()).unwrap();
        assert_ne!(c.public(), a.public());
        assert_eq!(std::fs::read(&path).unwrap().len(), 32);
    }
}
