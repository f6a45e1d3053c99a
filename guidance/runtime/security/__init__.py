"""The secure Zenoh profile: certificates (pki), access control (acl), configs on disk (profile),
and why a refused connection was refused (diagnose). See docs/security.md."""
