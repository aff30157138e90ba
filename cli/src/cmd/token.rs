//! `evsbox token`: the phone API's device tokens and the operator's admin tokens.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Subcommand};

use evsbox_api::tokens::Role;

use super::Context;

/// Tokens: device tokens for the phone API, admin tokens for the operator's page on the LAN;
/// issue (printed once), revoke, list.
#[derive(Args)]
pub struct TokenArgs {
    #[command(subcommand)]
    command: TokenCommand,
    /// Token file (default: the `[gateway] tokens_file` of the config).
    #[arg(long, global = true)]
    tokens_file: Option<PathBuf>,
}

#[derive(Subcommand)]
enum TokenCommand {
    /// Issues a token for a device; it is printed once and stored only as a hash.
    Issue {
        /// Device name (for the list and the logs).
        name: String,
        /// An admin token (the operator's page and /metrics when `[gateway] admin_listen` is
        /// on the LAN), which the phone API refuses.
        #[arg(long, conflicts_with = "contributes")]
        admin: bool,
        /// The device's localized queries may refresh the lifelong map (off by default; see
        /// `evsbox token contribute`).
        #[arg(long)]
        contributes: bool,
    },
    /// Lets a device's localized queries refresh the lifelong map (`--off`: stops it). Turn
    /// it on for the venue's own devices and trusted apps, not for every visitor.
    Contribute {
        /// Token id (from `evsbox token list`).
        id: String,
        /// Stop it contributing.
        #[arg(long)]
        off: bool,
    },
    /// Revokes a token by its id.
    Revoke {
        /// Token id (from `evsbox token list`).
        id: String,
    },
    /// Lists the tokens (ids, names, dates; never the secrets).
    List {
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
}

impl TokenArgs {
    /// Issues, revokes or lists.
    pub fn run(self, ctx: &Context) -> anyhow::Result<ExitCode> {
        let path = match self.tokens_file {
            Some(p) => p,
            None => ctx.config.value("gateway.tokens_file")?,
        };
        let mut store = evsbox_api::tokens::TokenStore::open(&path)?;
        match self.command {
            TokenCommand::Issue {
                name,
                admin,
                contributes,
            } => {
                let role = if admin { Role::Admin } else { Role::Device };
                let (token, record) = store.issue_with_role(&name, role)?;
                if contributes {
                    store.set_contributes(&record.id, true)?;
                }
                eprintln!(
                    "{} token {} for {} (shown once; stored hashed in {})",
                    role.as_str(),
                    record.id,
                    record.name,
                    path.display()
                );
                println!("{token}");
            }
            TokenCommand::Contribute { id, off } => {
                store.set_contributes(&id, !off)?;
                eprintln!(
                    "token {id}: {}",
                    if off {
                        "no longer contributes to the lifelong map"
                    } else {
                        "its localized queries may refresh the lifelong map"
                    }
                );
            }
            TokenCommand::Revoke { id } => {
                store.revoke(&id)?;
                eprintln!("token {id} revoked");
            }
            TokenCommand::List { json } => {
                super::print_json_or(json, store.list(), || {
                    store
                        .list()
                        .iter()
                        .map(|t| {
                            format!(
                                "{}  {:<24} {:<6} issued {}  {}{}\n",
                                t.id,
                                t.name,
                                t.role.as_str(),
                                t.issued_unix_s,
                                if t.revoked { "revoked" } else { "live" },
                                if t.contributes { ", contributes" } else { "" }
                            )
                        })
                        .collect()
                })?;
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}
